"""Device links on real ptys, TCP/UDP loopback and python-can virtual/slcan: data, unplug,
replug, stall, backoff."""
import asyncio
import os
import time
import tty

import can
import pytest

from gateway.config import ConfigError, DeviceConfig
from gateway.transports import DeviceTask, can_bus_kwargs, can_record, open_can, parse_can_records


def dev(port, transport="serial", **kw):
    base = dict(name="imu", role="imu", driver="stim300", transport=transport, port=port,
                rate_hz=100.0, baudrate=115200 if transport == "serial" else None,
                reconnect_min_s=0.05, reconnect_max_s=0.4, stall_timeout_s=0.3)
    base.update(kw)
    return DeviceConfig(**base)


class Sink:
    def __init__(self):
        self.chunks = []
        self.states = []

    def data(self, data, arrival_ns):
        self.chunks.append((data, arrival_ns))

    def state(self, state, why):
        self.states.append(state)

    @property
    def bytes(self):
        return b"".join(c for c, _ in self.chunks)


async def until(pred, timeout=3.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        await asyncio.sleep(0.01)
    return pred()


def new_pty(link_path):
    master, slave = os.openpty()
    tty.setraw(slave)
    tmp = str(link_path) + ".new"
    os.symlink(os.ttyname(slave), tmp)
    os.replace(tmp, link_path)          # the "USB device" reappears at the same path
    return master, slave


async def start(task):
    return asyncio.create_task(task.run())


async def stop(task, runner):
    task.stop()
    await asyncio.wait_for(runner, 3.0)
    assert task.state == "stopped"


async def test_serial_pty_data_unplug_and_replug(tmp_path):
    path = tmp_path / "ttyIMU"
    master, slave = new_pty(path)
    sink = Sink()
    task = DeviceTask(dev(str(path), stall_timeout_s=5.0), sink.data, on_state=sink.state)
    runner = await start(task)
    try:
        assert await until(lambda: task.state == "up")
        os.write(master, b"hello")
        assert await until(lambda: sink.bytes == b"hello")
        assert abs(sink.chunks[0][1] - time.time_ns()) < 1e9        # arrival is CLOCK_REALTIME
        os.close(master)                                             # unplug
        os.close(slave)
        assert await until(lambda: task.counters["losses"] == 1)
        assert "lost" in sink.states
        assert await until(lambda: task.counters["open_failures"] >= 2)   # retried with backoff
        assert task.state == "connecting" and task.health()["next_backoff_s"] > 0.05
        master, slave = new_pty(path)                                # replug
        assert await until(lambda: task.state == "up" and task.counters["connects"] == 2)
        await asyncio.sleep(0.05)
        os.write(master, b"again")
        assert await until(lambda: sink.bytes == b"helloagain")
        h = task.health()
        assert h["state"] == "up" and h["next_backoff_s"] == 0.05 and h["bytes"] == 10
    finally:
        await stop(task, runner)
        for fd in (master, slave):
            try:
                os.close(fd)
            except OSError:
                pass


async def test_serial_stall_reopens_then_recovers(pty_pair):
    fds, path = pty_pair
    sink = Sink()
    task = DeviceTask(dev(path, stall_timeout_s=0.2), sink.data, on_state=sink.state)
    runner = await start(task)
    try:
        assert await until(lambda: task.state == "up")
        assert await until(lambda: task.counters["stalls"] >= 1)       # nothing written
        assert "stalled" in sink.states and task.last_error.startswith("stalled")
        assert await until(lambda: task.counters["connects"] >= 2)     # reopened
        await asyncio.sleep(0.05)
        for _ in range(20):                                           # the device talks again
            os.write(fds["master"], b"x" * 10)
            await asyncio.sleep(0.02)
        assert b"x" * 50 in sink.bytes
        assert task.state == "up"
    finally:
        await stop(task, runner)


async def test_serial_socket_url_and_tcp_reconnect(port):
    clients = []

    async def device(reader, writer):        # a device on TCP: sends, then drops the link
        clients.append(writer)
        writer.write(b"$HEHDT,1.0,T*00\r\n")
        await writer.drain()
        await asyncio.sleep(0.1)
        writer.close()

    server = await asyncio.start_server(device, "127.0.0.1", port)
    try:
        for d in (dev(f"socket://127.0.0.1:{port}"), dev(f"127.0.0.1:{port}", transport="tcp")):
            sink = Sink()
            task = DeviceTask(d, sink.data)
            runner = await start(task)
            try:
                assert await until(lambda: task.counters["losses"] >= 1 and task.counters["connects"] >= 2)
                assert sink.bytes.startswith(b"$HEHDT,1.0,T*00\r\n$HEHDT")
            finally:
                await stop(task, runner)
    finally:
        server.close()
        await server.wait_closed()


async def test_udp_datagrams(port):
    sink = Sink()
    task = DeviceTask(dev(f"127.0.0.1:{port}", transport="udp", stall_timeout_s=5.0), sink.data)
    runner = await start(task)
    try:
        assert await until(lambda: task.state == "up")
        loop = asyncio.get_running_loop()
        tr, _ = await loop.create_datagram_endpoint(asyncio.DatagramProtocol, remote_addr=("127.0.0.1", port))
        tr.sendto(b"IX\x01")
        tr.sendto(b"IX\x02")
        assert await until(lambda: [c for c, _ in sink.chunks] == [b"IX\x01", b"IX\x02"])
        tr.close()
    finally:
        await stop(task, runner)


def test_can_record_roundtrip():
    msg = can.Message(arbitration_id=0x18FF1234, data=b"\x01\x02\x03", is_extended_id=True)
    rec = can_record(msg)
    assert rec[:4] == (0x18FF1234).to_bytes(4, "little") and rec[4] == 1 and rec[5] == 3
    assert parse_can_records(rec + can_record(can.Message(arbitration_id=5, data=b"", is_extended_id=False))) == \
        [(0x18FF1234, 1, b"\x01\x02\x03"), (5, 0, b"")]


async def test_can_virtual_bus():
    d = dev("gw-test-can", transport="can", driver="imu-can", can_interface="virtual", stall_timeout_s=5.0)
    sink = Sink()
    task = DeviceTask(d, sink.data)
    runner = await start(task)
    sender = can.Bus(interface="virtual", channel="gw-test-can")
    try:
        assert await until(lambda: task.state == "up")
        await asyncio.sleep(0.05)
        sender.send(can.Message(arbitration_id=0x101, data=bytes(range(8)), is_extended_id=False))
        assert await until(lambda: len(sink.chunks) == 1)
        assert parse_can_records(sink.chunks[0][0]) == [(0x101, 0, bytes(range(8)))]
    finally:
        sender.shutdown()
        await stop(task, runner)


async def test_can_slcan_over_pty(pty_pair):
    fds, path = pty_pair
    d = dev(path, transport="can", driver="imu-can", can_interface="slcan", stall_timeout_s=5.0)
    sink = Sink()
    task = DeviceTask(d, sink.data)
    runner = await start(task)
    try:
        assert await until(lambda: task.state == "up")
        await asyncio.sleep(0.1)
        os.write(fds["master"], b"t10180102030405060708\r")
        assert await until(lambda: len(sink.chunks) == 1)
        assert parse_can_records(sink.chunks[0][0]) == [(0x101, 0, bytes(range(1, 9)))]
    finally:
        await stop(task, runner)


def can_dev(channel, interface="virtual", **options):
    return dev(channel, transport="can", driver="imu-can", can_interface=interface,
               rate_hz=200.0, stall_timeout_s=5.0, driver_options=options)


async def test_can_fd_device_on_virtual_bus_receives_fd_frames():
    """variant "fd": the transport's bus is CAN FD and 64-byte FD frames (with and without bit
    rate switch) come through as polar.raw.can records the FD parser turns into samples."""
    from drivers.imu_can import ImuCanEncoder, ImuCanParser
    links = []

    async def opener(d):                 # the gateway's own opener, keeping the link to look at
        links.append(await open_can(d))
        return links[-1]

    sink = Sink()
    task = DeviceTask(can_dev("gw-test-canfd", variant="fd"), sink.data, opener=opener)
    runner = await start(task)
    sender = can.Bus(interface="virtual", channel="gw-test-canfd", fd=True,
                     protocol=can.CanProtocol.CAN_FD)
    enc = ImuCanEncoder(200.0, variant="fd")
    try:
        assert await until(lambda: task.state == "up")
        assert links[0].bus.protocol == can.CanProtocol.CAN_FD
        await asyncio.sleep(0.05)
        for k in range(5):
            msg, = enc.encode_messages((1e-5 * k, 0.0, -2e-5), (0.01, 0.0, 0.049), counter=k)
            msg.bitrate_switch = k % 2 == 1
            sender.send(msg)
        assert await until(lambda: len(sink.chunks) == 5)
        records = [r for c, _ in sink.chunks for r in parse_can_records(c)]
        assert [(i, f & 0x18, len(p)) for i, f, p in records] == \
            [(0x110, 0x08 | (0x10 if k % 2 else 0), 64) for k in range(5)]
        parser = ImuCanParser(200.0, variant="fd")
        samples = parser.feed(b"".join(c for c, _ in sink.chunks))
        assert [s.counter for s in samples] == list(range(5))
        assert samples[3].dtheta_s == pytest.approx((3e-5, 0.0, -2e-5), abs=1e-10)
    finally:
        sender.shutdown()
        await stop(task, runner)


async def test_classic_can_device_bus_stays_classic():
    link = await open_can(can_dev("gw-test-classic"))
    try:
        assert link.bus.protocol == can.CanProtocol.CAN_20
    finally:
        await link.close()


async def test_can_bus_arguments_fd_for_socketcan(monkeypatch, tmp_path):
    """socketcan (not available on this kernel, so can.Bus is recorded): fd=True exactly for an
    FD device: variant "fd" or a dbc whose messages are FD frames; bit rates stay the OS's."""
    from drivers.imu_can import DEFAULT_DBC
    made, real_bus = [], can.Bus

    def fake_bus(**kwargs):
        made.append(kwargs)
        return real_bus(interface="virtual", channel="gw-test-fake")

    monkeypatch.setattr(can, "Bus", fake_bus)
    cases = [({"variant": "fd"}, True), ({}, False), ({"variant": "classic"}, False),
             ({"dbc": str(DEFAULT_DBC["fd"])}, True), ({"dbc": str(DEFAULT_DBC["classic"])}, False)]
    for options, fd in cases:
        want = {"interface": "socketcan", "channel": "can0", "bitrate": 500000,
                **({"fd": True} if fd else {})}
        assert can_bus_kwargs(can_dev("can0", "socketcan", **options)) == want, options
    for options, fd in cases[:2]:        # and open_can hands exactly those to can.Bus
        link = await open_can(can_dev("can0", "socketcan", **options))
        await link.close()
        assert made[-1] == can_bus_kwargs(can_dev("can0", "socketcan", **options))
        assert made[-1].get("fd", False) is fd
    assert can_bus_kwargs(can_dev("gw-v", variant="fd")) == {
        "interface": "virtual", "channel": "gw-v", "fd": True, "protocol": can.CanProtocol.CAN_FD}


def test_can_fd_device_on_slcan_is_a_configuration_error(pty_pair):
    fds, path = pty_pair
    with pytest.raises(ConfigError) as err:
        DeviceTask(can_dev(path, "slcan", variant="fd"), lambda data, t: None)
    assert str(err.value).startswith('devices.imu.can_interface: "slcan" cannot open CAN FD')
    DeviceTask(can_dev(path, "slcan"), lambda data, t: None)          # classic: fine


def test_run_exits_2_for_can_fd_on_slcan(tmp_path, capsys, port):
    from gateway.cli import main as cli_main
    cfg = tmp_path / "fd-slcan.toml"
    cfg.write_text(f"""[site]
latitude_deg = 85.0
longitude_deg = 10.0
[devices.imu]
role = "imu"
driver = "imu-can"
transport = "can"
port = "/dev/ttyACM0"
can_interface = "slcan"
rate_hz = 200
driver_options = {{variant = "fd"}}
[zenoh]
listen = ["tcp/127.0.0.1:{port}"]
""")
    assert cli_main(["run", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert err.startswith('polar-gateway: devices.imu.can_interface: "slcan" cannot open CAN FD'), \
        err
