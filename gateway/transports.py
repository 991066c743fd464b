"""Device links: bytes from serial, CAN, UDP or TCP, kept up with reconnects and stall checks.

One DeviceTask per configured device. It opens the link, reads with a stall timeout (no bytes
for `DeviceConfig.stall_s`), and on any loss or stall closes the link and opens it again after
an exponential backoff (reconnect_min_s doubling up to reconnect_max_s; back to the minimum
once data flows again). It never raises out of run(): the service stays up and health shows
the state: connecting -> up -> stalled | lost -> connecting ... -> stopped.

Every read is handed on as (bytes, arrival CLOCK_REALTIME ns). CAN frames are handed on as
`polar.raw.can` records (interfaces.md: id u32 LE | flags u8 | length u8 | data), the same
bytes a capture stores, so live data and replay take the same path. A CAN device whose frames
are CAN FD (imu-can variant "fd") gets an FD bus (`can_bus_kwargs`).
"""
from __future__ import annotations

import asyncio
import logging
import struct
import time
from typing import Awaitable, Callable, Protocol

from gateway.config import ConfigError, DeviceConfig, host_port

log = logging.getLogger(__name__)

OnData = Callable[[bytes, int], None]


class DeviceLost(Exception):
    """The link is gone (EOF, I/O error); the task reconnects."""


class Link(Protocol):
    async def read(self) -> tuple[bytes, int]: ...
    async def close(self) -> None: ...


# ---------------------------------------------------------------- serial (and socket://)

class StreamLink:
    """An asyncio byte stream: a serial port through pyserial-asyncio-fast, or TCP."""

    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter):
        self.reader, self.writer = reader, writer

    async def read(self) -> tuple[bytes, int]:
        try:
            data = await self.reader.read(65536)
        except (OSError, asyncio.IncompleteReadError) as exc:
            raise DeviceLost(str(exc) or type(exc).__name__) from None
        except Exception as exc:   # serial.SerialException and friends
            raise DeviceLost(str(exc) or type(exc).__name__) from None
        if not data:
            raise DeviceLost("end of stream")
        return data, time.time_ns()

    async def close(self) -> None:
        self.writer.close()
        try:
            await asyncio.wait_for(self.writer.wait_closed(), 1.0)
        except Exception:          # closing a dead port may fail again: it is closed either way
            pass


async def open_serial(dev: DeviceConfig) -> StreamLink:
    """Any pyserial URL: a device path, socket://host:port, rfc2217://..."""
    import serial_asyncio_fast
    reader, writer = await serial_asyncio_fast.open_serial_connection(
        url=dev.port, baudrate=dev.baudrate or 115200)
    return StreamLink(reader, writer)


async def open_tcp(dev: DeviceConfig) -> StreamLink:
    """StdBin/NMEA over Ethernet: the device is the TCP server, we connect to it."""
    host, port = host_port(dev.port)
    reader, writer = await asyncio.open_connection(host, port)
    return StreamLink(reader, writer)


# ---------------------------------------------------------------- UDP

class _UdpProtocol(asyncio.DatagramProtocol):
    def __init__(self, queue: asyncio.Queue, counters: dict):
        self.queue, self.counters = queue, counters

    def datagram_received(self, data: bytes, addr) -> None:
        if self.queue.full():              # bounded: the oldest datagram goes
            self.queue.get_nowait()
            self.counters["dropped"] += 1
        self.queue.put_nowait((data, time.time_ns()))

    def error_received(self, exc: Exception) -> None:
        if self.queue.full():
            self.queue.get_nowait()
        self.queue.put_nowait((exc, time.time_ns()))


class UdpLink:
    """Datagrams the device sends to our host:port (`port` = the local address to bind)."""

    def __init__(self, transport, queue: asyncio.Queue, counters: dict):
        self.transport, self.queue, self.counters = transport, queue, counters

    async def read(self) -> tuple[bytes, int]:
        item, t = await self.queue.get()
        if isinstance(item, Exception):
            raise DeviceLost(str(item))
        return item, t

    async def close(self) -> None:
        self.transport.close()


async def open_udp(dev: DeviceConfig) -> UdpLink:
    host, port = host_port(dev.port)
    queue: asyncio.Queue = asyncio.Queue(maxsize=1024)
    counters = {"dropped": 0}
    loop = asyncio.get_running_loop()
    transport, _ = await loop.create_datagram_endpoint(
        lambda: _UdpProtocol(queue, counters), local_addr=(host, port))
    return UdpLink(transport, queue, counters)


# ---------------------------------------------------------------- CAN

def can_record(msg) -> bytes:
    """A python-can Message as a polar.raw.can record (interfaces.md)."""
    flags = (int(bool(msg.is_extended_id)) | int(bool(msg.is_remote_frame)) << 1
             | int(bool(msg.is_error_frame)) << 2 | int(bool(msg.is_fd)) << 3
             | int(bool(msg.bitrate_switch)) << 4)
    data = bytes(msg.data or b"")
    return struct.pack("<IBB", msg.arbitration_id, flags, len(data)) + data


def parse_can_records(data: bytes) -> list[tuple[int, int, bytes]]:
    """(arbitration id, flags, payload) of each record in a byte string."""
    out, pos = [], 0
    while pos + 6 <= len(data):
        ident, flags, n = struct.unpack_from("<IBB", data, pos)
        out.append((ident, flags, bytes(data[pos + 6:pos + 6 + n])))
        pos += 6 + n
    return out


class CanLink:
    """python-can bus + Notifier feeding an asyncio reader (socketcan, virtual, slcan)."""

    def __init__(self, bus, notifier, reader):
        self.bus, self.notifier, self.reader = bus, notifier, reader

    async def read(self) -> tuple[bytes, int]:
        msg = await self.reader.get_message()
        # python-can's receive timestamp (kernel time on socketcan) is closer than ours
        t = round(msg.timestamp * 1e9) if msg.timestamp else time.time_ns()
        return can_record(msg), t

    async def close(self) -> None:
        try:
            self.notifier.stop(timeout=1.0)
        finally:
            self.bus.shutdown()


# python-can interfaces the gateway can open as CAN FD. socketcan: fd=True (CAN_RAW_FD_FRAMES;
# the bit rates, nominal and data, are the OS's: ip link set can0 type can bitrate 500000
# dbitrate 2000000 fd on). virtual: fd=True and protocol CAN_FD (no bit rates). slcan is not one:
# the Lawicel protocol has no FD, python-can's FD frames on slcan are the CANable 2.0 firmware's
# extension and need a data bit rate, which the configuration has no key for.
CAN_FD_INTERFACES = ("socketcan", "virtual")


def can_fd(dev: DeviceConfig) -> bool:
    """Whether the device sends CAN FD frames: an imu-can device whose messages are FD, i.e.
    ``driver_options.variant = "fd"`` (the shipped sins_fd.dbc) or a ``dbc`` whose messages
    the parser uses are FD frames (cantools' is_fd: VFrameFormat *CAN_FD)."""
    if dev.driver != "imu-can":
        return False
    try:
        from drivers import registry
        parser = registry.create(dev.driver, dev.as_driver_dict())
    except Exception:      # a bad option is the parser's configuration error, reported there
        return dev.driver_options.get("variant") == "fd"
    return any(m.is_fd for m in parser.parts.values())


def can_bus_kwargs(dev: DeviceConfig) -> dict:
    """The can.Bus arguments for a device; ConfigError for CAN FD on an interface without it."""
    fd = can_fd(dev)
    if fd and dev.can_interface not in CAN_FD_INTERFACES:
        raise ConfigError(
            f'devices.{dev.name}.can_interface: "{dev.can_interface}" cannot open CAN FD, which '
            f'the device\'s driver_options need (variant "fd" or an FD dbc); use '
            f'{" or ".join(CAN_FD_INTERFACES)}')
    kwargs: dict = {"interface": dev.can_interface, "channel": dev.port}
    if dev.can_interface != "virtual":
        kwargs["bitrate"] = dev.can_bitrate   # slcan sets it; socketcan's is the OS's (ip link)
    if dev.can_interface == "slcan":
        kwargs["sleep_after_open"] = 0.0   # the default sleeps 2 s
    if fd:
        kwargs["fd"] = True
        if dev.can_interface == "virtual":
            import can
            kwargs["protocol"] = can.CanProtocol.CAN_FD
    return kwargs


async def open_can(dev: DeviceConfig) -> CanLink:
    import can
    kwargs = can_bus_kwargs(dev)
    # bus creation may block (slcan opens a serial port): keep it off the loop
    bus = await asyncio.to_thread(lambda: can.Bus(**kwargs))
    try:
        reader = can.AsyncBufferedReader()
        notifier = can.Notifier(bus, [reader], loop=asyncio.get_running_loop())
    except BaseException:
        bus.shutdown()
        raise
    return CanLink(bus, notifier, reader)


OPENERS: dict[str, Callable[[DeviceConfig], Awaitable[Link]]] = {
    "serial": open_serial, "tcp": open_tcp, "udp": open_udp, "can": open_can,
}


def check_device(dev: DeviceConfig) -> None:
    """ConfigError now (exit 2) for what opening the link would only find out later: CAN FD
    on an interface without it. `run` checks before it opens a recorder or a session."""
    if dev.transport == "can" and dev.can_interface not in CAN_FD_INTERFACES:
        can_bus_kwargs(dev)


# ---------------------------------------------------------------- the device task

class DeviceTask:
    """Keeps one device link up and hands its bytes to on_data; never raises."""

    def __init__(self, dev: DeviceConfig, on_data: OnData,
                 opener: Callable[[DeviceConfig], Awaitable[Link]] | None = None,
                 on_state: Callable[[str, str], None] | None = None):
        self.dev = dev
        self.on_data = on_data
        self.on_state = on_state
        if opener is None:
            check_device(dev)
        self.opener = opener or OPENERS[dev.transport]
        self.state = "connecting"
        self.state_since = time.monotonic()
        self.last_error: str | None = None
        self.last_data_mono: float | None = None
        self.counters = {"connects": 0, "open_failures": 0, "losses": 0, "stalls": 0,
                         "reads": 0, "bytes": 0, "handler_errors": 0}
        self._stop = asyncio.Event()
        self._delay = dev.reconnect_min_s

    def _set_state(self, state: str, why: str = "") -> None:
        if state != self.state:
            self.state, self.state_since = state, time.monotonic()
            log.info("device %s: %s %s", self.dev.name, state, why)
            if self.on_state:
                self.on_state(state, why)

    def stop(self) -> None:
        self._stop.set()

    async def run(self) -> None:
        try:
            while not self._stop.is_set():
                link = await self._connect()
                if link is None:
                    continue
                try:
                    await self._pump(link)
                finally:
                    await link.close()
                if not self._stop.is_set():
                    await self._sleep_backoff()
        finally:
            self._set_state("stopped")

    async def _connect(self) -> Link | None:
        self._set_state("connecting")
        try:
            link = await asyncio.wait_for(self.opener(self.dev), 10.0)
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            self.counters["open_failures"] += 1
            self.last_error = f"open: {exc}" if str(exc) else f"open: {type(exc).__name__}"
            await self._sleep_backoff()
            return None
        self.counters["connects"] += 1
        self._set_state("up")
        return link

    async def _pump(self, link: Link) -> None:
        """Read until loss, stall or stop. The reads run in their own task with a plain
        await per read (cheap at kHz rates); this task only checks, a few times per stall
        period, whether bytes still come."""
        opened = time.monotonic()
        reader = asyncio.ensure_future(self._read_loop(link))
        stop_wait = asyncio.ensure_future(self._stop.wait())
        check = max(0.01, self.dev.stall_s / 5.0)
        try:
            while True:
                done, _ = await asyncio.wait({reader, stop_wait}, timeout=check,
                                             return_when=asyncio.FIRST_COMPLETED)
                if reader in done:
                    exc = reader.exception()
                    self.counters["losses"] += 1
                    self.last_error = f"lost: {exc}" if exc else "lost: reader ended"
                    self._set_state("lost", self.last_error)
                    return
                if stop_wait in done:
                    return
                quiet = time.monotonic() - max(self.last_data_mono or opened, opened)
                if quiet > self.dev.stall_s:
                    self.counters["stalls"] += 1
                    self.last_error = f"stalled: no bytes for {self.dev.stall_s:g} s"
                    self._set_state("stalled", self.last_error)
                    return
        finally:
            for t in (reader, stop_wait):
                t.cancel()
            await asyncio.gather(reader, stop_wait, return_exceptions=True)

    async def _read_loop(self, link: Link) -> None:
        while True:
            data, arrival_ns = await link.read()   # DeviceLost ends the task: _pump sees it
            self._deliver(data, arrival_ns)

    def _deliver(self, data: bytes, arrival_ns: int) -> None:
        self.counters["reads"] += 1
        self.counters["bytes"] += len(data)
        self.last_data_mono = time.monotonic()
        self._delay = self.dev.reconnect_min_s     # data flows: the next outage starts small
        if self.state != "up":
            self._set_state("up")
        try:
            self.on_data(data, arrival_ns)
        except Exception:          # a bug downstream must not kill the link; it is counted
            self.counters["handler_errors"] += 1
            log.exception("device %s: handler failed", self.dev.name)

    async def _sleep_backoff(self) -> None:
        delay, self._delay = self._delay, min(self._delay * 2.0, self.dev.reconnect_max_s)
        try:
            await asyncio.wait_for(self._stop.wait(), delay)
        except asyncio.TimeoutError:
            pass

    def health(self) -> dict:
        now = time.monotonic()
        return {
            "state": self.state,
            "state_for_s": round(now - self.state_since, 3),
            "transport": self.dev.transport,
            "port": self.dev.port,
            "last_data_age_s": None if self.last_data_mono is None else round(now - self.last_data_mono, 3),
            "last_error": self.last_error,
            "next_backoff_s": self._delay,
            **self.counters,
        }
