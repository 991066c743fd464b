"""Zenoh side of the gateway: the session, its publications, the status queryable, liveliness.

zenoh-python is synchronous and calls handlers on its own threads. Everything here is safe to
call from any thread: publishers are thread-safe, and the queryables only read pre-encoded
bytes that the owner swaps in atomically. A session left open hangs the interpreter at exit
(zenoh-python #434), so ZenohIO is a context manager and must be closed.

Keys below the prefix (interfaces.md): align/state, align/result (kept for late joiners),
sensors/<device>, health, status (queryable), alive (liveliness token).
"""
from __future__ import annotations

import json
import logging
import math
from typing import Any

import zenoh

from gateway.config import ZenohConfig

log = logging.getLogger(__name__)

SCHEMA_STATE = "polar.align.state/1"
SCHEMA_HEALTH = "polar.health/1"
SCHEMA_STATUS = "polar.status/1"
SCHEMA_IMU = "polar.sensor.imu/1"
SCHEMA_ATTITUDE = "polar.sensor.attitude/1"


def encoding(schema: str) -> zenoh.Encoding:
    """application/json with the schema name, e.g. ``application/json;polar.align.state/1``."""
    return zenoh.Encoding.APPLICATION_JSON.with_schema(schema)


def _clean(value: Any) -> Any:
    """JSON-safe copy: NaN/inf become null (missing is not zero, and JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_clean(v) for v in value]
    if hasattr(value, "tolist"):          # numpy arrays and scalars
        return _clean(value.tolist())
    return value


def _np_default(value: Any) -> Any:
    """numpy arrays and non-float scalars (json handles float64, a float subclass)."""
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def dumps(payload: dict) -> bytes:
    """Compact JSON. The fast path serialises as is; only a payload that holds NaN or an
    infinity (rare: JSON has neither) takes the slow path that turns them into null."""
    text = json.dumps(payload, separators=(",", ":"), default=_np_default)
    if "NaN" in text or "Infinity" in text:
        text = json.dumps(_clean(payload), allow_nan=False, separators=(",", ":"))
    return text.encode()


def session_config(zc: ZenohConfig, timestamping: bool = True) -> zenoh.Config:
    """The gateway session: interfaces.md defaults unless the operator widened them."""
    doc: dict[str, Any] = {
        "mode": zc.mode,
        "scouting": {"multicast": {"enabled": zc.multicast_scouting},
                     "gossip": {"enabled": zc.gossip_scouting}},
        "listen": {"endpoints": list(zc.listen)},
        "connect": {"endpoints": list(zc.connect)},
        # the advanced publisher's cache (late joiners of align/result) needs HLC timestamps
        "timestamping": {"enabled": timestamping},
    }
    tls = {k: v for k, v in vars(zc.tls).items() if v not in ("", False)}
    if tls:
        doc["transport"] = {"link": {"tls": tls}}
    return zenoh.Config.from_json5(json.dumps(doc))


def client_config(connect: list[str] | tuple[str, ...]) -> zenoh.Config:
    """A consumer session (listen, status, tests): peer, connect only, no scouting, no listener."""
    return zenoh.Config.from_json5(json.dumps({
        "mode": "peer",
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "listen": {"endpoints": []},
        "connect": {"endpoints": list(connect)},
    }))


class ZenohIO:
    """The gateway's publications, queryables and liveliness token on one session."""

    def __init__(self, zc: ZenohConfig):
        self.zc = zc
        self.prefix = zc.prefix
        self.session: zenoh.Session | None = None
        self._decls: list[Any] = []
        self._sensor_pubs: dict[str, Any] = {}
        self._status_bytes = dumps({"state": None, "health": None})
        self._result_bytes: bytes | None = None
        self._status_provider = None
        self.counters = {"state": 0, "result": 0, "sensors": 0, "health": 0,
                         "status_queries": 0, "put_errors": 0}

    # ---- lifecycle
    def open(self) -> "ZenohIO":
        self.session = zenoh.open(session_config(self.zc))
        try:
            self._declare()
        except BaseException:
            self.close()
            raise
        return self

    def _declare(self) -> None:
        s = self.session
        p = self.prefix
        # express: sent at once, not batched with other messages (latency over throughput)
        self._pub_state = s.declare_publisher(
            f"{p}/align/state", encoding=encoding(SCHEMA_STATE),
            congestion_control=zenoh.CongestionControl.DROP, express=True)
        self._pub_health = s.declare_publisher(
            f"{p}/health", encoding=encoding(SCHEMA_HEALTH),
            congestion_control=zenoh.CongestionControl.DROP)
        self._pub_result = self._declare_result_publisher(f"{p}/align/result")
        self._decls += [self._pub_state, self._pub_health, self._pub_result]
        self._decls.append(s.declare_queryable(f"{p}/status", self._on_status_query))
        self._decls.append(s.declare_queryable(f"{p}/align/result", self._on_result_query))
        self._decls.append(s.liveliness().declare_token(f"{p}/alive"))

    def _declare_result_publisher(self, key: str):
        """BLOCK: a result must not be dropped. The advanced publisher's cache serves
        zenoh.ext AdvancedSubscribers with history; plain `get` goes to _on_result_query."""
        kwargs = dict(encoding=encoding(SCHEMA_STATE),
                      congestion_control=zenoh.CongestionControl.BLOCK,
                      priority=zenoh.Priority.DATA_HIGH, express=True)
        try:
            import zenoh.ext as zext
            return zext.declare_advanced_publisher(
                self.session, key, cache=zext.CacheConfig(1), publisher_detection=True, **kwargs)
        except (ImportError, AttributeError, zenoh.ZError) as exc:
            log.warning("advanced publisher unavailable (%s); late joiners use get", exc)
            return self.session.declare_publisher(key, **kwargs)

    def close(self) -> None:
        """Undeclare everything (the token last goes away with the session) and close."""
        for d in reversed(self._decls + list(self._sensor_pubs.values())):
            try:
                d.undeclare()
            except Exception:  # already gone with a broken session: closing must go on
                pass
        self._decls.clear()
        self._sensor_pubs.clear()
        if self.session is not None:
            self.session.close()
            self.session = None

    def __enter__(self) -> "ZenohIO":
        return self if self.session is not None else self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- queryables (zenoh threads)
    def _on_status_query(self, query: zenoh.Query) -> None:
        self.counters["status_queries"] += 1
        provider = self._status_provider
        data = self._status_bytes if provider is None else dumps(provider())
        query.reply(f"{self.prefix}/status", data, encoding=encoding(SCHEMA_STATUS))
        query.drop()   # ends the reply stream now instead of at the getter's timeout

    def _on_result_query(self, query: zenoh.Query) -> None:
        data = self._result_bytes
        if data is not None:
            query.reply(f"{self.prefix}/align/result", data, encoding=encoding(SCHEMA_STATE))
        query.drop()

    # ---- publications (any thread)
    def set_status(self, payload: dict) -> None:
        self._status_bytes = dumps(payload)

    def set_status_provider(self, provider) -> None:
        """provider() -> the status payload, called on the query's (zenoh) thread: encoding
        happens per query, not per state. It must only read immutable snapshots."""
        self._status_provider = provider

    def _put(self, pub, payload: dict, counter: str) -> bytes:
        data = dumps(payload)
        try:
            pub.put(data)
            self.counters[counter] += 1
        except zenoh.ZError as exc:
            self.counters["put_errors"] += 1
            log.warning("put %s failed: %s", counter, exc)
        return data

    def publish_state(self, payload: dict) -> None:
        self._put(self._pub_state, payload, "state")

    def publish_result(self, payload: dict) -> None:
        """Blocking put (congestion control BLOCK): call it off the engine's thread."""
        self._result_bytes = dumps(payload)
        self._put(self._pub_result, payload, "result")

    def publish_health(self, payload: dict) -> None:
        self._put(self._pub_health, payload, "health")

    def publish_sample(self, device: str, payload: dict, schema: str) -> None:
        pub = self._sensor_pubs.get(device)
        if pub is None:
            pub = self.session.declare_publisher(
                f"{self.prefix}/sensors/{device}", encoding=encoding(schema),
                congestion_control=zenoh.CongestionControl.DROP)
            self._sensor_pubs[device] = pub
        self._put(pub, payload, "sensors")
