"""`python3 -m gateway` is `polar-gateway`."""
from gateway.cli import main

raise SystemExit(main())
