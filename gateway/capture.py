"""Record and read MCAP captures (raw device bytes, CAN frames, out/ JSON, truth) and CAN logs.

The file format is the contract of interfaces.md, "Capture file (HIL): MCAP"; docs/capture.md
describes it as implemented, with the crash-safety and rotation policies.

Writing: `CaptureWriter`. The public `add_*` methods only append a tuple to a bounded deque
(drops are counted, never blocking the caller); one background thread encodes, writes MCAP
chunks, and closes a chunk plus `fsync`s the file every `flush_s` seconds, so a crash or power
cut loses at most the records of the last `flush_s` (+ one poll period).

Reading: `read_capture(path)` uses mcap's indexed reader on a complete file and falls back to
mcap's streaming reader when the summary is missing (a truncated or still-open file); then it
returns every complete chunk up to the cut and says `truncated=True`.
`read_can_log(path, device, driver)` reads candump `.log`, `.asc` and `.blf` through python-can
and yields the same `RawRecord`s.
"""

from __future__ import annotations

import collections
import json
import os
import re
import struct
import threading
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, NamedTuple

import zstandard
from mcap.exceptions import EndOfFile, McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader
from mcap.writer import CompressionType, Writer

FORMAT_VERSION = "1"
METADATA_NAME = "polar-gateway"
ENCODING_SERIAL = "polar.raw.serial"
ENCODING_CAN = "polar.raw.can"
ENCODING_JSON = "json"
SCHEMA_ENCODING_JSONSCHEMA = "jsonschema"
JSON_SCHEMA_DIALECT = "https://json-schema.org/draft/2020-12/schema"
TRUTH_TOPIC = "truth"
MCAP_MAGIC = b"\x89MCAP0\r\n"

# CAN flags byte of polar.raw.can (interfaces.md).
FLAG_EXTENDED = 0x01
FLAG_REMOTE = 0x02
FLAG_ERROR = 0x04
FLAG_FD = 0x08
FLAG_BRS = 0x10
_CAN_HEADER = struct.Struct("<IBB")

_KIND_BY_ENCODING = {ENCODING_SERIAL: "serial", ENCODING_CAN: "can"}
_ENCODING_BY_KIND = {"serial": ENCODING_SERIAL, "can": ENCODING_CAN, "json": ENCODING_JSON}

TRUTH_SCHEMA: dict[str, Any] = {
    "$schema": JSON_SCHEMA_DIALECT,
    "title": "polar.truth/1",
    "type": "object",
    "properties": {
        "t_host_ns": {"type": "integer"},
        "q_b_to_e": {"type": "array", "items": {"type": "number"}, "minItems": 4, "maxItems": 4},
        "lat_deg": {"type": "number"},
        "lon_deg": {"type": "number"},
    },
    "required": ["t_host_ns", "q_b_to_e", "lat_deg", "lon_deg"],
}


# ---------------------------------------------------------------------------------------------
# CAN payload layout
# ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class CanFrame:
    """One CAN frame as stored in `polar.raw.can`. `length` is the length byte: len(data),
    or for a remote frame (which carries no data) the requested DLC."""

    arbitration_id: int
    data: bytes
    extended: bool = False
    remote: bool = False
    error: bool = False
    fd: bool = False
    brs: bool = False
    length: int = -1

    def __post_init__(self) -> None:
        if self.length < 0:
            object.__setattr__(self, "length", len(self.data))


def pack_can(frame: CanFrame) -> bytes:
    """The `polar.raw.can` message data for one frame."""
    flags = (
        (FLAG_EXTENDED if frame.extended else 0)
        | (FLAG_REMOTE if frame.remote else 0)
        | (FLAG_ERROR if frame.error else 0)
        | (FLAG_FD if frame.fd else 0)
        | (FLAG_BRS if frame.brs else 0)
    )
    data = b"" if frame.remote else bytes(frame.data)
    return _CAN_HEADER.pack(frame.arbitration_id, flags, frame.length) + data


def unpack_can(payload: bytes) -> CanFrame:
    """Parse `polar.raw.can` message data; ValueError if the length byte disagrees."""
    if len(payload) < _CAN_HEADER.size:
        raise ValueError(f"polar.raw.can message too short: {len(payload)} bytes")
    arbitration_id, flags, length = _CAN_HEADER.unpack_from(payload)
    data = bytes(payload[_CAN_HEADER.size:])
    remote = bool(flags & FLAG_REMOTE)
    if len(data) != (0 if remote else length):
        raise ValueError(f"polar.raw.can length byte {length} but {len(data)} data bytes")
    return CanFrame(
        arbitration_id=arbitration_id,
        data=data,
        extended=bool(flags & FLAG_EXTENDED),
        remote=remote,
        error=bool(flags & FLAG_ERROR),
        fd=bool(flags & FLAG_FD),
        brs=bool(flags & FLAG_BRS),
        length=length,
    )


# ---------------------------------------------------------------------------------------------
# JSON schemas for out/ channels
# ---------------------------------------------------------------------------------------------

def infer_json_schema(payload: Any, title: str) -> dict[str, Any]:
    """A JSON Schema describing the structure of one example payload (what Foxglove needs to
    list plottable fields). A null value gives `{}` (anything): its later type is unknown."""
    schema = {"$schema": JSON_SCHEMA_DIALECT, "title": title}
    schema.update(_infer(payload))
    return schema


def _infer(value: Any) -> dict[str, Any]:
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        value = value.tolist()
    if value is None:
        return {}
    if isinstance(value, bool):
        return {"type": "boolean"}
    if isinstance(value, (int, float)):
        return {"type": "number"}
    if isinstance(value, str):
        return {"type": "string"}
    if isinstance(value, dict):
        return {"type": "object", "properties": {str(k): _infer(v) for k, v in value.items()}}
    if isinstance(value, (list, tuple)):
        return {"type": "array", "items": _infer(value[0]) if value else {}}
    raise TypeError(f"cannot describe {type(value).__name__} in a JSON Schema")


def _json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _encode_json(payload: Any) -> bytes:
    return json.dumps(payload, separators=(",", ":"), default=_json_default).encode()


# ---------------------------------------------------------------------------------------------
# Writer
# ---------------------------------------------------------------------------------------------

@dataclass
class _Stream:
    """One logical channel; re-registered in every rotated file."""

    topic: str
    kind: str  # "serial" | "can" | "json"
    metadata: dict[str, str]
    schema: dict[str, Any] | None = None  # json only; inferred from the first payload if None


def rotated_path(path: str | os.PathLike, index: int) -> Path:
    """Name of file `index` of a rotated capture: run.mcap -> run.0000.mcap, run.0001.mcap..."""
    p = Path(path)
    return p.with_name(f"{p.stem}.{index:04d}{p.suffix}")


def rotated_paths(path: str | os.PathLike) -> list[Path]:
    """The existing files of a capture in order: `path` itself, or its rotated pieces."""
    p = Path(path)
    pattern = re.compile(re.escape(p.stem) + r"\.(\d{4,})" + re.escape(p.suffix) + "$")
    pieces = sorted(
        (int(m.group(1)), c) for c in p.parent.glob(f"{p.stem}.*{p.suffix}")
        if (m := pattern.match(c.name))
    )
    if pieces:
        return [c for _, c in pieces]
    return [p] if p.exists() else []


def devices_from_config(config_toml: str) -> dict[str, tuple[str, str]]:
    """{device: (driver, kind)} from the [devices.*] tables; ValueError if not TOML."""
    try:
        config = tomllib.loads(config_toml)
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"capture config is not valid TOML: {exc}") from None
    devices = {}
    for name, table in config.get("devices", {}).items():
        if isinstance(table, dict) and "driver" in table:
            kind = "can" if table.get("transport") == "can" else "serial"
            devices[name] = (str(table["driver"]), kind)
    return devices


class CaptureWriter:
    """Records a capture; thread-safe `add_*` calls that only enqueue.

    `flush_s`: period of chunk close + flush + fsync (the crash-loss bound).
    `chunk_bytes`: a chunk is also closed when it grows past this.
    `queue_max`: records waiting for the writer thread; beyond it records are dropped, counted.
    Rotation: a new file when the current one reaches `rotate_bytes` or is `rotate_s` old;
    with rotation on, files are named by `rotated_path(path, i)`, else `path` itself.
    """

    def __init__(
        self,
        path: str | os.PathLike,
        config_toml: str,
        rotate_bytes: int | None = None,
        rotate_s: float | None = None,
        *,
        flush_s: float = 0.5,
        chunk_bytes: int = 256 * 1024,
        queue_max: int = 200_000,
        poll_s: float = 0.01,
    ) -> None:
        self._path = Path(path)
        self._config_toml = config_toml
        self._rotate_bytes = rotate_bytes
        self._rotate_s = rotate_s
        self._flush_s = flush_s
        self._chunk_bytes = chunk_bytes
        self._queue_max = queue_max
        self._poll_s = poll_s
        self._queue: collections.deque = collections.deque()
        self._streams: list[_Stream] = []
        self._serial_ids: dict[str, int] = {}
        self._can_ids: dict[str, int] = {}
        self._json_ids: dict[str, int] = {}
        self._register_lock = threading.Lock()
        self._drop_lock = threading.Lock()
        self._dropped = 0
        self._written = 0
        self._errors = 0
        self._closed = False
        self.paths: list[Path] = []
        self.failure: BaseException | None = None
        for device, (driver, kind) in devices_from_config(config_toml).items():
            self._raw_stream(device, driver, kind)
        self._stop = threading.Event()
        self._file_ready = threading.Event()
        self._thread = threading.Thread(target=self._run, name="capture-writer", daemon=True)
        self._thread.start()
        # Open the first file before returning, so a bad path fails here and not silently.
        self._file_ready.wait()
        if self.failure is not None:
            self._thread.join()
            raise self.failure

    # --- hot path: enqueue only -------------------------------------------------------------

    def add_serial(self, device: str, driver: str, data: bytes, log_time_ns: int) -> bool:
        """Bytes exactly as one read returned them. False if dropped (queue full)."""
        sid = self._serial_ids.get(device)
        if sid is None:
            sid = self._raw_stream(device, driver, "serial")
        return self._put((sid, log_time_ns, bytes(data)))

    def add_can(
        self,
        device: str,
        driver: str,
        arbitration_id: int,
        data: bytes,
        log_time_ns: int,
        extended: bool = False,
        remote: bool = False,
        error: bool = False,
        fd: bool = False,
        brs: bool = False,
        dlc: int | None = None,
    ) -> bool:
        """One CAN frame; `dlc` is only needed for a remote frame. False if dropped."""
        sid = self._can_ids.get(device)
        if sid is None:
            sid = self._raw_stream(device, driver, "can")
        frame = (arbitration_id, bytes(data), extended, remote, error, fd, brs, dlc)
        return self._put((sid, log_time_ns, frame))

    def add_out(self, key: str, payload: dict, log_time_ns: int) -> bool:
        """A published payload on `out/<key>`. The dict is encoded later on the writer
        thread: the caller must not mutate it afterwards."""
        sid = self._json_ids.get("out/" + key)
        if sid is None:
            sid = self._json_stream("out/" + key, None)
        return self._put((sid, log_time_ns, payload))

    def add_truth(
        self,
        t_host_ns: int,
        q_b_to_e: Any,
        lat_deg: float,
        lon_deg: float,
        log_time_ns: int | None = None,
    ) -> bool:
        """One simulator truth sample on `truth`; log_time defaults to t_host_ns."""
        sid = self._json_ids.get(TRUTH_TOPIC)
        if sid is None:
            sid = self._json_stream(TRUTH_TOPIC, TRUTH_SCHEMA)
        payload = {"t_host_ns": int(t_host_ns), "q_b_to_e": q_b_to_e,
                   "lat_deg": lat_deg, "lon_deg": lon_deg}
        return self._put((sid, t_host_ns if log_time_ns is None else log_time_ns, payload))

    def _put(self, item: tuple) -> bool:
        if self._closed:
            raise RuntimeError("capture writer is closed")
        # deque.append is atomic under the GIL: no lock on the hot path; the size bound is
        # approximate by at most the number of producer threads.
        if len(self._queue) >= self._queue_max:
            with self._drop_lock:
                self._dropped += 1
            return False
        self._queue.append(item)
        return True

    # --- stream registration (first record of a device or key only) ---------------------------

    def _raw_stream(self, device: str, driver: str, kind: str) -> int:
        with self._register_lock:
            ids, other = ((self._serial_ids, self._can_ids) if kind == "serial"
                          else (self._can_ids, self._serial_ids))
            if device in other:
                raise ValueError(f"device {device!r} is already recorded with another kind")
            if device not in ids:
                stream = _Stream(f"raw/{device}", kind, {"driver": driver})
                ids[device] = self._append_stream(stream)
            return ids[device]

    def _json_stream(self, topic: str, schema: dict | None) -> int:
        with self._register_lock:
            if topic not in self._json_ids:
                self._json_ids[topic] = self._append_stream(_Stream(topic, "json", {}, schema))
            return self._json_ids[topic]

    def _append_stream(self, stream: _Stream) -> int:
        self._streams.append(stream)
        return len(self._streams) - 1

    # --- lifecycle --------------------------------------------------------------------------

    def stats(self) -> dict[str, int]:
        """Counters: written, dropped (queue full), errors (unencodable records), queued, files."""
        return {"written": self._written, "dropped": self._dropped, "errors": self._errors,
                "queued": len(self._queue), "files": len(self.paths)}

    def close(self) -> None:
        """Write what is queued, finish the file (summary, footer); re-raise a writer failure."""
        if not self._closed:
            self._closed = True
            self._stop.set()
            self._thread.join()
        if self.failure is not None:
            raise self.failure

    def __enter__(self) -> "CaptureWriter":
        return self

    def __exit__(self, *exc_info: Any) -> None:
        self.close()

    # --- writer thread ----------------------------------------------------------------------

    def _run(self) -> None:
        try:
            self._open_file()
        except BaseException as exc:  # reported by __init__
            self.failure = exc
            self._file_ready.set()
            return
        self._file_ready.set()
        try:
            self._loop()
            self._finish_file()
        except BaseException as exc:  # e.g. disk full: stop writing, report on close()
            self.failure = exc

    def _loop(self) -> None:
        while True:
            stopping = self._stop.is_set()
            # Small batches keep the flush period and the rotation size bound under load.
            n = self._drain(max_items=256)
            now = time.monotonic()
            if now - self._synced_at >= self._flush_s:
                self._sync()
            more = self._queue or not stopping  # no empty last piece at close
            if more and self._rotation_due(now):
                self._rotate()
            if stopping and not self._queue:
                return
            if n == 0:
                self._stop.wait(self._poll_s)

    def _drain(self, max_items: int) -> int:
        queue, n = self._queue, 0
        while queue and n < max_items:
            self._write(*queue.popleft())
            n += 1
        return n

    def _write(self, sid: int, log_time_ns: int, payload: Any) -> None:
        stream = self._streams[sid]
        try:
            data = self._encode(stream, payload)
            cid = self._cids.get(sid)
            if cid is None:
                cid = self._register(sid, stream, payload)
        except (TypeError, ValueError, OverflowError, struct.error):
            self._errors += 1  # one bad record must not stop the recording
            return
        seq = self._seq[sid] = self._seq.get(sid, -1) + 1
        self._mcap.add_message(cid, log_time_ns, data, log_time_ns, seq)
        self._written += 1

    @staticmethod
    def _encode(stream: _Stream, payload: Any) -> bytes:
        if stream.kind == "serial":
            return payload
        if stream.kind == "can":
            arb, data, ext, rtr, err, fd, brs, dlc = payload
            length = dlc if (rtr and dlc is not None) else len(data)
            return pack_can(CanFrame(arb, data, ext, rtr, err, fd, brs, length))
        return _encode_json(payload)

    def _register(self, sid: int, stream: _Stream, payload: Any) -> int:
        schema_id = 0
        if stream.kind == "json":
            if stream.schema is None:
                stream.schema = infer_json_schema(payload, f"polar.{stream.topic}")
            schema_id = self._mcap.register_schema(
                stream.schema["title"], SCHEMA_ENCODING_JSONSCHEMA,
                json.dumps(stream.schema).encode())
        cid = self._mcap.register_channel(
            stream.topic, _ENCODING_BY_KIND[stream.kind], schema_id, dict(stream.metadata))
        self._cids[sid] = cid
        return cid

    def _open_file(self) -> None:
        index = len(self.paths)
        rotating = self._rotate_bytes is not None or self._rotate_s is not None
        path = rotated_path(self._path, index) if rotating else self._path
        self._file = open(path, "wb")
        self.paths.append(path)
        self._mcap = Writer(self._file, chunk_size=self._chunk_bytes,
                            compression=CompressionType.ZSTD)
        self._mcap.start(profile="", library="polar-gateway")
        self._mcap.add_metadata(METADATA_NAME, {
            "format": FORMAT_VERSION, "config": self._config_toml, "file_index": str(index)})
        self._cids: dict[int, int] = {}
        self._seq: dict[int, int] = {}
        # Known channels go into every file, so each piece is self-contained. Json streams
        # whose schema is not known yet are registered with their first record.
        for sid, stream in enumerate(list(self._streams)):
            if stream.kind != "json" or stream.schema is not None:
                self._register(sid, stream, None)
        self._opened_at = time.monotonic()
        self._sync()
        _fsync_dir(path.parent)  # the new directory entry must survive a power cut too

    def _sync(self) -> None:
        # Closing the chunk makes everything so far readable from a truncated file; fsync makes
        # it survive a power cut, not just a process crash.
        self._mcap.flush()
        os.fsync(self._file.fileno())
        self._synced_at = time.monotonic()

    def _rotation_due(self, now: float) -> bool:
        if self._rotate_s is not None and now - self._opened_at >= self._rotate_s:
            return True
        return self._rotate_bytes is not None and self._file.tell() >= self._rotate_bytes

    def _rotate(self) -> None:
        self._finish_file()
        self._open_file()

    def _finish_file(self) -> None:
        self._mcap.finish()
        self._file.flush()
        os.fsync(self._file.fileno())
        self._file.close()


def _fsync_dir(directory: Path) -> None:
    fd = os.open(directory, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# ---------------------------------------------------------------------------------------------
# Reader
# ---------------------------------------------------------------------------------------------

class RawRecord(NamedTuple):
    """One raw record: payload is bytes (kind "serial") or a CanFrame (kind "can")."""

    log_time_ns: int
    device: str
    driver: str
    kind: str
    payload: Any


class JsonRecord(NamedTuple):
    log_time_ns: int
    topic: str
    payload: Any


@dataclass(frozen=True)
class DeviceChannel:
    device: str
    driver: str
    kind: str  # "serial" | "can"


@dataclass
class Capture:
    """What `read_capture` found. `truncated`: the file has no valid end (crash, power cut or
    still being written); the records are those of every complete chunk before the cut."""

    path: Path
    metadata: dict[str, str]
    devices: dict[str, DeviceChannel]
    topics: dict[str, str]  # every channel topic -> message encoding
    schemas: dict[str, dict]  # json topic -> its JSON Schema
    truncated: bool
    _indexed: bool = field(default=False, repr=False)

    @property
    def config_toml(self) -> str | None:
        return self.metadata.get("config")

    @property
    def format(self) -> str | None:
        return self.metadata.get("format")

    def records(self) -> Iterator[RawRecord]:
        """The raw device records in log_time order (file order among equal times)."""
        for channel, message in self._messages(_is_raw_channel):
            kind = _KIND_BY_ENCODING[channel.message_encoding]
            payload = message.data if kind == "serial" else unpack_can(message.data)
            yield RawRecord(message.log_time, channel.topic[len("raw/"):],
                            channel.metadata.get("driver", ""), kind, payload)

    def json_messages(self, prefix: str = "") -> Iterator[JsonRecord]:
        """Decoded json channels (out/..., truth) whose topic starts with `prefix`."""
        def wanted(channel: Channel) -> bool:
            return channel.message_encoding == ENCODING_JSON and channel.topic.startswith(prefix)
        for channel, message in self._messages(wanted):
            yield JsonRecord(message.log_time, channel.topic, json.loads(message.data))

    def _messages(self, wanted) -> Iterator[tuple[Channel, Message]]:
        if self._indexed:
            yield from _indexed_messages(self.path, wanted)
        else:
            yield from _scan(self.path, wanted, collect=True).messages


def _is_raw_channel(channel: Channel) -> bool:
    return channel.topic.startswith("raw/") and channel.message_encoding in _KIND_BY_ENCODING


def read_capture(path: str | os.PathLike) -> Capture:
    """Open one capture file (a complete or truncated MCAP). ValueError if it is not MCAP."""
    path = Path(path)
    found = _read_summary(path)
    if found is None:
        found = _scan(path, lambda channel: False, collect=False)
    channels = found.channels
    devices = {
        c.topic[len("raw/"):]: DeviceChannel(c.topic[len("raw/"):], c.metadata.get("driver", ""),
                                             _KIND_BY_ENCODING[c.message_encoding])
        for c in channels if _is_raw_channel(c)
    }
    schemas = {}
    for c in channels:
        schema = found.schemas.get(c.schema_id)
        if schema is not None and schema.encoding == SCHEMA_ENCODING_JSONSCHEMA:
            schemas[c.topic] = json.loads(schema.data)
    return Capture(path, found.metadata, devices, {c.topic: c.message_encoding for c in channels},
                   schemas, found.truncated, _indexed=not found.truncated)


@dataclass
class _Found:
    metadata: dict[str, str]
    channels: list[Channel]
    schemas: dict[int, Schema]
    truncated: bool
    messages: list[tuple[Channel, Message]] = field(default_factory=list)


def _read_summary(path: Path) -> _Found | None:
    """Channels and metadata from the summary of a complete file; None if there is none."""
    try:
        with open(path, "rb") as f:
            reader = SeekingReader(f)
            summary = reader.get_summary()
            if summary is None or not summary.chunk_indexes:
                return None
            metadata = _polar_metadata(reader.iter_metadata())
    except (McapError, EndOfFile, OSError, ValueError, struct.error):
        return None  # no valid footer or summary: the streaming reader takes over
    return _Found(metadata, list(summary.channels.values()), dict(summary.schemas), False)


def _indexed_messages(path: Path, wanted) -> Iterator[tuple[Channel, Message]]:
    with open(path, "rb") as f:
        reader = SeekingReader(f)
        topics = [c.topic for c in reader.get_summary().channels.values() if wanted(c)]
        if not topics:
            return
        for _schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
            yield channel, message


def _polar_metadata(records) -> dict[str, str]:
    for record in records:
        if record.name == METADATA_NAME:
            return dict(record.metadata)
    return {}


class _WholeReads:
    """A file whose reads return all the bytes asked for, or b"" at a cut: mcap's reader then
    raises EndOfFile instead of parsing a half record."""

    def __init__(self, f) -> None:
        self._f = f

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        return data if n < 0 or len(data) == n else b""


# What a damaged tail can raise inside mcap's streaming reader (cut, zero-filled blocks after a
# power cut, a chunk whose CRC fails).
_DAMAGED_TAIL = (EndOfFile, McapError, CRCValidationError, zstandard.ZstdError, struct.error,
                 UnicodeDecodeError, ValueError)


def _scan(path: Path, wanted, collect: bool) -> _Found:
    """Read a file front to back with mcap's streaming reader, stopping cleanly at the cut."""
    found = _Found({}, [], {}, truncated=True)
    channels: dict[int, Channel] = {}
    with open(path, "rb") as f:
        # A cut inside the magic, or zero-filled blocks after a power cut, is an empty capture.
        head = f.read(len(MCAP_MAGIC)).rstrip(b"\0")
        if not MCAP_MAGIC.startswith(head):
            raise ValueError(f"{path} is not an MCAP file")
        f.seek(0)
        reader = StreamReader(_WholeReads(f), validate_crcs=True)
        try:
            for record in reader.records:
                _take(record, found, channels, wanted, collect)
            found.truncated = False  # reached the footer and the closing magic
        except _DAMAGED_TAIL:
            pass  # everything before the damaged record has been taken
    found.channels = list(channels.values())
    # Sort by log time like the indexed reader; `sorted` is stable, so file order breaks ties.
    found.messages.sort(key=lambda cm: cm[1].log_time)
    return found


def _take(record, found: _Found, channels: dict[int, Channel], wanted, collect: bool) -> None:
    if isinstance(record, Metadata) and record.name == METADATA_NAME:
        found.metadata = dict(record.metadata)
    elif isinstance(record, Schema):
        found.schemas[record.id] = record
    elif isinstance(record, Channel):
        channels[record.id] = record
    elif collect and isinstance(record, Message):
        channel = channels.get(record.channel_id)
        if channel is not None and wanted(channel):
            found.messages.append((channel, record))


# ---------------------------------------------------------------------------------------------
# CAN logs (candump .log, .asc, .blf) through python-can
# ---------------------------------------------------------------------------------------------

CAN_LOG_SUFFIXES = (".log", ".asc", ".blf")


def read_can_log(path: str | os.PathLike, device: str, driver: str) -> Iterator[RawRecord]:
    """The frames of a CAN log as RawRecords of `device`, in file order. `.asc` is read with
    absolute timestamps (python-can's default is relative to the first frame); its header
    time has a millisecond base, so its absolute times can be off by up to ~1 ms."""
    import can  # python-can is slow to import; only log replay needs it

    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in CAN_LOG_SUFFIXES:
        raise ValueError(f"{path}: not a CAN log ({', '.join(CAN_LOG_SUFFIXES)})")
    options = {"relative_timestamp": False} if suffix == ".asc" else {}
    with can.LogReader(path, **options) as reader:
        for msg in reader:
            yield RawRecord(round(msg.timestamp * 1e9), device, driver, "can", _frame_of(msg))


def _frame_of(msg) -> CanFrame:
    remote = bool(msg.is_remote_frame)
    return CanFrame(
        arbitration_id=msg.arbitration_id,
        data=b"" if remote else bytes(msg.data),
        extended=bool(msg.is_extended_id),
        remote=remote,
        error=bool(msg.is_error_frame),
        fd=bool(msg.is_fd),
        brs=bool(msg.bitrate_switch),
        length=msg.dlc if remote else len(msg.data),
    )
