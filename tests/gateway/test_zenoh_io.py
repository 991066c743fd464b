"""ZenohIO over real loopback sessions: keys, encodings, queryables, late joiners, liveliness."""
import json
import threading
import time

import zenoh
import zenoh.ext as zext

from gateway.config import ZenohConfig
from gateway.zenoh_io import ZenohIO, dumps, session_config


def wait_for(pred, timeout=3.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def zcfg(port, prefix="t/gw"):
    return ZenohConfig(prefix=prefix, listen=(f"tcp/127.0.0.1:{port}",))


def test_default_session_is_loopback_peer_without_scouting():
    c = session_config(ZenohConfig())
    assert json.loads(c.get_json("mode")) == "peer"
    assert json.loads(c.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(c.get_json("scouting/multicast/enabled")) is False
    assert json.loads(c.get_json("scouting/gossip/enabled")) is False


def test_dumps_turns_nan_into_null():
    assert json.loads(dumps({"a": float("nan"), "b": [1.0, float("inf")], "c": None})) == \
        {"a": None, "b": [1.0, None], "c": None}


def test_publications_encodings_and_queryables(port, client):
    with ZenohIO(zcfg(port)) as zio:
        c = client(port)
        got, lock = [], threading.Lock()

        def on(s):
            with lock:
                got.append((str(s.key_expr), json.loads(s.payload.to_bytes()), str(s.encoding)))
        sub = c.declare_subscriber("t/gw/**", on)
        assert wait_for(lambda: len(c.info.peers_zid()) == 1)
        time.sleep(0.2)   # let the subscription reach the gateway
        zio.publish_state({"phase": "coarse", "sigma_deg": {"roll": None}})
        zio.publish_health({"devices": {}})
        zio.publish_sample("imu", {"t_ns": 1}, "polar.sensor.imu/1")
        zio.publish_result({"phase": "aligned", "heading_true_deg": 12.5})
        assert wait_for(lambda: len(got) == 4)
        by_key = {k: (p, e) for k, p, e in got}
        assert by_key["t/gw/align/state"] == ({"phase": "coarse", "sigma_deg": {"roll": None}},
                                              "application/json;polar.align.state/1")
        assert by_key["t/gw/health"][1] == "application/json;polar.health/1"
        assert by_key["t/gw/sensors/imu"][1] == "application/json;polar.sensor.imu/1"
        assert by_key["t/gw/align/result"][0]["heading_true_deg"] == 12.5
        sub.undeclare()

        zio.set_status({"state": {"phase": "fine"}, "health": None})
        t0 = time.monotonic()
        replies = list(c.get("t/gw/status", timeout=2.0))
        assert time.monotonic() - t0 < 1.0        # the reply stream ends without the timeout
        assert [json.loads(r.ok.payload.to_bytes()) for r in replies] == [{"state": {"phase": "fine"}, "health": None}]
        assert str(replies[0].ok.encoding) == "application/json;polar.status/1"
        replies = list(c.get("t/gw/align/result", timeout=2.0))
        assert [json.loads(r.ok.payload.to_bytes())["phase"] for r in replies] == ["aligned"]
        assert zio.counters["state"] == 1 and zio.counters["status_queries"] == 1


def test_result_get_before_any_result_has_no_reply(port, client):
    with ZenohIO(zcfg(port)) as zio:
        c = client(port)
        assert wait_for(lambda: len(c.info.peers_zid()) == 1)
        assert list(c.get("t/gw/align/result", timeout=1.0)) == []


def test_late_joiner_advanced_subscriber_gets_last_result(port, client):
    with ZenohIO(zcfg(port)) as zio:
        zio.publish_result({"n": 1})
        zio.publish_result({"n": 2})
        c = client(port)
        assert wait_for(lambda: len(c.info.peers_zid()) == 1)
        got = []
        sub = zext.declare_advanced_subscriber(
            c, "t/gw/align/result", lambda s: got.append(json.loads(s.payload.to_bytes())),
            history=zext.HistoryConfig(detect_late_publishers=True))
        assert wait_for(lambda: got == [{"n": 2}])
        sub.undeclare()


def test_liveliness_token_appears_and_disappears(port, client):
    events = []
    zio = ZenohIO(zcfg(port)).open()
    try:
        c = client(port)
        sub = c.liveliness().declare_subscriber(
            "t/gw/alive", lambda s: events.append((str(s.key_expr), s.kind)), history=True)
        assert wait_for(lambda: events == [("t/gw/alive", zenoh.SampleKind.PUT)])
    finally:
        zio.close()
    assert wait_for(lambda: events[-1] == ("t/gw/alive", zenoh.SampleKind.DELETE))
    sub.undeclare()


def test_listening_on_a_busy_port_raises_and_leaves_nothing_open(port):
    with ZenohIO(zcfg(port)):
        try:
            ZenohIO(zcfg(port)).open()
        except zenoh.ZError as exc:
            assert "Address already in use" in str(exc)
        else:
            raise AssertionError("second listener on the same port opened")
