"""The `polar-gateway` command: run | demo | emulate | simulate | record | replay | decode | listen | status.

Exit codes (interfaces.md): 0 success, 2 usage or configuration error (one line naming the bad
key or argument, no traceback), 1 runtime failure (one line).
"""
from __future__ import annotations

import argparse
import asyncio
import json
import logging
import signal
import sys
import time

from gateway.config import DEFAULT_LISTEN, ConfigError, load_config

EXIT_OK, EXIT_FAIL, EXIT_USAGE = 0, 1, 2
DEFAULT_CONNECT = DEFAULT_LISTEN
DEFAULT_PREFIX = "uuv/uuv1"


class UsageError(Exception):
    """A bad argument: exit 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):          # argparse prints usage and exits 2; we want one line
        raise UsageError(f"{self.prog}: {message}")


def fail(message: str, code: int = EXIT_FAIL) -> int:
    print(f"polar-gateway: {message}", file=sys.stderr)
    return code


# ---------------------------------------------------------------- run

def cmd_run(args) -> int:
    from gateway.pipeline import build_parsers, make_engine
    from gateway.transports import check_device
    cfg = load_config(args.config)
    parsers = build_parsers(cfg)
    engine = make_engine(cfg)
    for dev in cfg.devices.values():     # before a recorder file or a session is opened
        check_device(dev)
    return asyncio.run(_serve(cfg, parsers, engine))


async def _serve(cfg, parsers, engine, time_scale: float = 1.0, on_pipeline=None) -> int:
    """The service: signals first (a SIGTERM while opening still stops cleanly), then the
    session, the optional recorder, the pipeline; everything closed on the way out."""
    from gateway.pipeline import Pipeline
    from gateway.zenoh_io import ZenohIO
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)
    recorder = _open_recorder(cfg)
    try:
        with _open_zenoh(ZenohIO, cfg.zenoh) as zio:
            pipe = Pipeline(cfg, zio, engine, parsers, time_scale=time_scale, recorder=recorder)
            if on_pipeline is not None:
                on_pipeline(pipe, stop)
            await pipe.run(stop)
    finally:
        if recorder is not None:
            recorder.close()
    return EXIT_OK


class RuntimeFailure(Exception):
    """A runtime failure with a one-line message: exit 1."""


def _open_zenoh(cls, zc):
    import zenoh
    try:
        return cls(zc).open()
    except zenoh.ZError as exc:
        text = str(exc)
        if "Address already in use" in text:
            raise RuntimeFailure(f"zenoh.listen: {', '.join(zc.listen)}: address already in use "
                                 "(another gateway running?)") from None
        raise RuntimeFailure(f"zenoh: cannot open the session: {text.split(' at /')[0]}") from None


def _open_recorder(cfg):
    if not cfg.record.path:
        return None
    from gateway.capture import CaptureWriter
    try:
        return CaptureWriter(cfg.record.path, cfg.source_text, rotate_bytes=cfg.record.rotate_bytes,
                             rotate_s=cfg.record.rotate_s or None)
    except OSError as exc:
        raise ConfigError(f"record.path: cannot write {cfg.record.path!r} ({exc.strerror})") from None


# ---------------------------------------------------------------- Zenoh clients

def _client_target(args) -> tuple[list[str], str]:
    """Endpoints to connect to and the key prefix: --connect/--prefix, else the gateway's
    own --config (its listen endpoints), else the interfaces.md defaults."""
    connect, prefix = args.connect, args.prefix
    if args.config:
        cfg = load_config(args.config)
        connect = connect or [e.replace("0.0.0.0", "127.0.0.1") for e in cfg.zenoh.listen]
        prefix = prefix or cfg.zenoh.prefix
    connect = connect or [DEFAULT_CONNECT]
    for ep in connect:
        proto, sep, rest = ep.partition("/")
        if not sep or not rest:
            raise UsageError(f"--connect: expected an endpoint such as tcp/127.0.0.1:7447, got {ep!r}")
    return connect, (prefix or DEFAULT_PREFIX).strip("/")


def _open_client(connect: list[str]):
    import zenoh
    from gateway.zenoh_io import client_config
    session = zenoh.open(client_config(connect))
    end = time.monotonic() + 2.0          # connect is asynchronous: give it a moment
    while not session.info.peers_zid() and time.monotonic() < end:
        time.sleep(0.02)
    return session


def _decode_payload(sample) -> object:
    data = sample.payload.to_bytes()
    try:
        return json.loads(data)
    except ValueError:
        return data.decode("utf-8", "replace")


def cmd_listen(args) -> int:
    import zenoh
    connect, prefix = _client_target(args)
    key = args.keyexpr or f"{prefix}/**"
    stop = {"flag": False}
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.update(flag=True))
    n = 0
    end = None if args.duration is None else time.monotonic() + args.duration
    with _open_client(connect) as session:
        if not session.info.peers_zid():
            print(f"polar-gateway listen: nobody at {', '.join(connect)} yet; waiting", file=sys.stderr)
        # a channel handler: no zenoh callback thread, so nothing can hang the exit
        sub = session.declare_subscriber(key, zenoh.handlers.RingChannel(4096))
        try:
            while not stop["flag"] and (end is None or time.monotonic() < end):
                sample = sub.try_recv()
                if sample is None:
                    time.sleep(0.005)
                    continue
                line = {"key": str(sample.key_expr), "encoding": str(sample.encoding),
                        "payload": _decode_payload(sample)}
                print(json.dumps(line), flush=True)
                n += 1
                if args.count is not None and n >= args.count:
                    break
        finally:
            sub.undeclare()
    return EXIT_OK


def cmd_status(args) -> int:
    connect, prefix = _client_target(args)
    with _open_client(connect) as session:
        replies = list(session.get(f"{prefix}/status", timeout=args.timeout))
    for r in replies:
        if r.ok is not None:
            print(json.dumps(_decode_payload(r.ok), indent=None if args.compact else 2))
            return EXIT_OK
    errors = [r.err.payload.to_string() for r in replies if r.err is not None]
    why = f" ({'; '.join(errors)})" if errors else ""
    return fail(f"status: no gateway answered on {prefix}/status via {', '.join(connect)}{why}")


# ---------------------------------------------------------------- delegated

def cmd_decode(argv: list[str]) -> int:
    from drivers import decode
    return decode.main(argv)


# ---------------------------------------------------------------- argument parsing

def build_parser() -> _Parser:
    p = _Parser(prog="polar-gateway",
                description="Polar grid-frame initial alignment gateway (SINS + OCTANS -> Zenoh).")
    p.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv: debug)")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    s = sub.add_parser("run", help="the service: drivers, pipeline, engine, Zenoh publishing")
    s.add_argument("--config", required=True, metavar="FILE", help="TOML configuration")
    s.set_defaults(func=cmd_run)

    s = sub.add_parser("demo", help="emulated devices on ptys, the full pipeline, live progress")
    s.add_argument("--latitude", type=float, default=85.0, metavar="DEG")
    s.add_argument("--speed", type=float, default=3.0, metavar="N",
                   help="time acceleration (default 3: the alignment takes about a minute; at higher "
                        "speeds the host's timing jitter, multiplied by N, shows in the error)")
    s.add_argument("--duration", type=float, default=None, metavar="S",
                   help="simulated seconds at most (default coarse + fine)")
    s.add_argument("--imu", choices=("serial", "can"), default="serial",
                   help="STIM300 on a pty, or the DBC IMU on a virtual CAN bus")
    s.add_argument("--longitude", type=float, default=10.0, metavar="DEG")
    s.add_argument("--seed", type=int, default=1, help="simulator seed")
    s.add_argument("--coarse-s", type=float, default=120.0, metavar="S")
    s.add_argument("--fine-s", type=float, default=480.0, metavar="S")
    s.add_argument("--listen", metavar="ENDPOINT",
                   help="Zenoh endpoint (default tcp/127.0.0.1:7447, or a free port if busy)")
    s.set_defaults(func=_demo_entry)

    s = sub.add_parser("emulate", help="only the emulated devices, for bench tests")
    s.add_argument("--config", required=True, metavar="FILE")
    s.set_defaults(func=_emulate_entry)

    s = sub.add_parser("simulate", help="write a synthetic capture (truth included)")
    s.add_argument("--out", required=True, metavar="FILE.mcap")
    s.add_argument("--latitude", type=float, default=85.0, metavar="DEG")
    s.add_argument("--longitude", type=float, default=10.0, metavar="DEG")
    s.add_argument("--duration", type=float, default=300.0, metavar="S")
    s.add_argument("--seed", type=int, default=1)
    s.add_argument("--coarse-s", type=float, default=120.0, metavar="S")
    s.add_argument("--fine-s", type=float, default=480.0, metavar="S")
    s.add_argument("--sea-state", type=float, default=1.0, metavar="K",
                   help="scale of the rocking motion (0 still, 1 default, 2 twice)")
    s.add_argument("--gyro-bias-dph", type=float, metavar="DPH", help="gyro bias per axis (default 0.01)")
    s.add_argument("--accel-bias-ug", type=float, metavar="UG", help="accelerometer bias per axis (default 100)")
    s.add_argument("--drop-prob", type=float, default=0.0, metavar="P", help="IMU datagrams lost on the link")
    s.add_argument("--garbage-prob", type=float, default=0.0, metavar="P",
                   help="random bytes before an IMU datagram (CAN: a frame with the unused ID 0x7F0)")
    s.add_argument("--imu", choices=("stim300", "kvh1750", "imu-can"), default="stim300",
                   help="IMU format: STIM300 0x93 or KVH 1750 on a 921600 baud serial line, or the "
                        "SINS DBC increments over CAN (500 kbit/s; default stim300)")
    s.add_argument("--can-fd", action="store_true",
                   help="with --imu imu-can: one 64-byte CAN FD frame per sample (sins_fd.dbc) "
                        "instead of four classic frames")
    s.add_argument("--imu-rate-hz", type=float, metavar="HZ",
                   help="IMU sample rate (default 200; at most what the link carries)")
    s.add_argument("--reference", choices=("octans-nmea", "octans-stdbin", "none"),
                   default="octans-nmea",
                   help="attitude reference: OCTANS NMEA, iXblue StdBin V3 (both 115200 baud, "
                        "10 Hz), or none (SINS-only alignment; default octans-nmea)")
    s.set_defaults(func=_simulate_entry)

    s = sub.add_parser("record", help="capture only (no engine): every device's bytes to MCAP")
    s.add_argument("--config", required=True, metavar="FILE", help="TOML configuration (devices)")
    s.add_argument("--out", metavar="FILE.mcap", help="output file (default: [record] path)")
    s.add_argument("--duration", type=float, metavar="S", help="stop after S seconds (default: at SIGTERM/SIGINT)")
    s.set_defaults(func=_record_entry)

    s = sub.add_parser("replay", help="captured bytes through the same drivers, pipeline and engine")
    s.add_argument("capture", metavar="CAPTURE")
    s.add_argument("--speed", default="max", metavar="1|N|max")
    s.add_argument("--output", metavar="FILE.jsonl")
    s.add_argument("--config", metavar="FILE", help="devices and site (default: the capture's own)")
    s.add_argument("--zenoh", action="store_true", help="also publish on the configuration's Zenoh session")
    s.add_argument("--prefix", metavar="KEY", help="key prefix of the JSONL and Zenoh output "
                   "(default: the configuration's [zenoh] prefix)")
    s.set_defaults(func=_replay_entry)

    sub.add_parser("decode", help="parse a raw byte file with one driver", add_help=False)

    for name, helptext in (("listen", "print what the gateway publishes"),
                           ("status", "query the running gateway's status")):
        s = sub.add_parser(name, help=helptext)
        if name == "listen":
            s.add_argument("keyexpr", nargs="?", metavar="KEYEXPR", help="default: <prefix>/**")
            s.add_argument("--count", type=int, metavar="N", help="exit after N messages")
            s.add_argument("--duration", type=float, metavar="S", help="exit after S seconds")
            s.set_defaults(func=cmd_listen)
        else:
            s.add_argument("--timeout", type=float, default=3.0, metavar="S")
            s.add_argument("--compact", action="store_true", help="one line of JSON")
            s.set_defaults(func=cmd_status)
        s.add_argument("--connect", action="append", metavar="ENDPOINT",
                       help=f"gateway endpoint (default {DEFAULT_CONNECT})")
        s.add_argument("--prefix", metavar="KEY", help=f"key prefix (default {DEFAULT_PREFIX})")
        s.add_argument("--config", metavar="FILE", help="take endpoint and prefix from the gateway's config")
    return p


def _demo_entry(args) -> int:
    from gateway import demo
    return demo.main(args)


def _emulate_entry(args) -> int:
    from gateway import emulate
    return emulate.main(args)


def _simulate_entry(args) -> int:
    if args.duration <= 0 or not -90.0 <= args.latitude <= 90.0:
        raise UsageError("polar-gateway simulate: --duration must be > 0 and --latitude within [-90, 90]")
    if args.sea_state < 0 or not (0 <= args.drop_prob < 1 and 0 <= args.garbage_prob < 1):
        raise UsageError("polar-gateway simulate: --sea-state must be >= 0, --drop-prob and "
                         "--garbage-prob within [0, 1)")
    from gateway import simulate
    problem = simulate.option_error(args.imu, args.reference, args.imu_rate_hz, args.can_fd)
    if problem:
        raise UsageError(f"polar-gateway simulate: {problem}")
    return simulate.main(args)


def _record_entry(args) -> int:
    from gateway import record
    return record.main(args)


def _replay_entry(args) -> int:
    from gateway import replay
    return replay.main(args)


def _setup_logging(verbose: int) -> None:
    level = logging.WARNING if verbose == 0 else logging.INFO if verbose == 1 else logging.DEBUG
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "decode":      # the drivers own decode's arguments and help
        return cmd_decode(argv[1:])
    try:
        args = build_parser().parse_args(argv)
        if not getattr(args, "func", None):
            build_parser().print_help()
            return EXIT_USAGE
        _setup_logging(args.verbose)
        return args.func(args)
    except UsageError as exc:
        print(exc, file=sys.stderr)
        return EXIT_USAGE
    except ConfigError as exc:
        return fail(str(exc), EXIT_USAGE)
    except RuntimeFailure as exc:
        return fail(str(exc))
    except KeyboardInterrupt:
        return EXIT_OK
    except Exception as exc:  # a runtime failure: one line, the traceback only with -vv
        logging.getLogger("gateway").debug("failure", exc_info=True)
        return fail(f"{type(exc).__name__}: {exc}".replace("\n", " "))


if __name__ == "__main__":
    raise SystemExit(main())
