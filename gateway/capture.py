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
`Capture.record_arrays()` gives the same raw records as `records()`, in the same order, as numpy
arrays (`RawArrays`), ~30x faster: it parses the MCAP records itself (see "Bulk reader" below).
`read_can_log(path, device, driver)` reads candump `.log`, `.asc` and `.blf` through python-can
and yields the same `RawRecord`s.
"""

from __future__ import annotations

import collections
import heapq
import json
import os
import re
import struct
import threading
import time
import tomllib
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator, NamedTuple

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import (
    EndOfFile,
    McapError,
    RecordLengthLimitExceeded,
    UnsupportedCompressionError,
)
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import CRCValidationError, StreamReader, breakup_chunk, read_magic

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
        # here, not at the top: mcap.writer imports importlib.metadata (~10 ms of every replay)
        from mcap.writer import CompressionType, Writer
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

    def record_arrays(self) -> RawArrays:
        """The records of `records()`, same order, as arrays; see `RawArrays`. Raises where
        `records()` would raise, and also (unlike `records()` on a complete file, which does not
        check chunk CRCs) `CRCValidationError` for a chunk whose CRC does not match."""
        if self._indexed:
            return _indexed_arrays(self.path)
        return _scanned_arrays(self.path)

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
            # mcap's reader takes the footer without the closing magic: a file whose last
            # bytes were lost or zeroed (power cut) is not complete, whatever its footer says
            f.seek(-len(MCAP_MAGIC), os.SEEK_END)
            if f.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                return None
            f.seek(0)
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
# Bulk reader: the raw channels as arrays
# ---------------------------------------------------------------------------------------------
#
# `records()` builds an mcap Message object per record and merges them through mcap's heap;
# `record_arrays()` gets the same records without a Python object per record:
# 1. The chunks are read as mcap reads them, through the summary's chunk indexes on a complete
#    file, or, on a truncated one, by a walk of the top-level records that stops where `_scan`
#    (mcap's StreamReader) stops; they are decompressed (CRC checked) into one buffer.
# 2. The message offsets inside each chunk come from its message indexes (or, without them,
#    from a walk over the record headers); they are only candidates. numpy then checks that
#    they tile the chunk exactly as mcap's `breakup_chunk` reads it: a message record at each
#    offset, the next offset (or a run of non-message records, parsed by mcap's own record
#    classes, or the chunk end) right where it ends. A chunk that fails the check is read by
#    `breakup_chunk` itself, so the result is always what mcap gives.
# 3. Channel ids map to devices, non-raw channels are dropped, a stable sort on log time gives
#    the order of `records()` (log time, then file order), and the data are gathered in a few
#    numpy copies (one per distinct message length).

_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, length, channel_id, sequence, log/publish time
_OP_MESSAGE = int(Opcode.MESSAGE)
_MESSAGE_FIXED = 22  # the part of a message record's length before its data
_RECORD_HEAD = struct.Struct("<BQ")
_RECORD_SIZE_LIMIT = 4 * 2**30  # mcap's default record_size_limit
_INT64_MAX = 2**63 - 1
# The first 23 bytes of a message record (sequence and publish_time are not needed).
_HEAD = np.dtype({"names": ["opcode", "length", "channel_id", "log_time"],
                  "formats": ["u1", "<u8", "<u2", "<u8"], "offsets": [0, 1, 9, 15],
                  "itemsize": 23})
_RECORD_READERS = {
    Opcode.ATTACHMENT: Attachment.read, Opcode.ATTACHMENT_INDEX: AttachmentIndex.read,
    Opcode.CHANNEL: Channel.read, Opcode.CHUNK: Chunk.read, Opcode.CHUNK_INDEX: ChunkIndex.read,
    Opcode.DATA_END: DataEnd.read, Opcode.FOOTER: Footer.read, Opcode.HEADER: Header.read,
    Opcode.METADATA: Metadata.read, Opcode.METADATA_INDEX: MetadataIndex.read,
    Opcode.SCHEMA: Schema.read, Opcode.STATISTICS: Statistics.read,
    Opcode.SUMMARY_OFFSET: SummaryOffset.read,
}


@dataclass
class RawArrays:
    """The raw records of a capture, as `Capture.records()` gives them, in arrays.

    Record i: device `devices[device[i]]`, whose channel has driver `drivers[device[i]]` and
    kind `kinds[device[i]]` ("serial" | "can"); logged at `log_time_ns[i]`; message data
    `data[end[i - 1]:end[i]]` (from 0 for i = 0): the bytes as read for serial, the
    `polar.raw.can` bytes as stored for CAN (`pack_can(record.payload)` for every frame whose
    flags byte has no bits beyond bit 4). One device index per distinct (device, driver, kind),
    the raw channels in channel order, so a name repeats only in a file whose channel for one
    device changes. `truncated` as `Capture.truncated`.
    """

    devices: list[str]
    drivers: list[str]
    kinds: list[str]
    log_time_ns: np.ndarray  # (n,) int64
    device: np.ndarray  # (n,) int16, index into devices
    data: bytes
    end: np.ndarray  # (n,) int64, end offset of each record's data in `data`
    truncated: bool

    def __len__(self) -> int:
        return len(self.log_time_ns)

    def payload(self, i: int) -> bytes:
        """The message data of record i."""
        i = range(len(self))[i]
        return self.data[int(self.end[i - 1]) if i else 0:int(self.end[i])]


class _BufReader:
    """A file over bytes in memory, with BytesIO's reads (short at the end)."""

    def __init__(self, buf, pos: int = 0) -> None:
        self._buf = memoryview(buf)
        self.pos = pos

    def read(self, n: int = -1) -> bytes:
        start = min(self.pos, len(self._buf))
        stop = len(self._buf) if n is None or n < 0 else min(start + n, len(self._buf))
        self.pos = stop
        return bytes(self._buf[start:stop])


@dataclass
class _Segment:
    """Records to search for messages: a decompressed chunk, or records re-encoded from what
    mcap parsed (`chunk` None: then `hints` are exact and `events` the channel records)."""

    data: Any  # bytes or a memoryview; None until the chunk is decompressed
    chunk: Chunk | None
    hints: list = field(default_factory=list)  # arrays of candidate message offsets
    walked: bool = False  # hints from a walk over the record headers, not a message index
    events: list = field(default_factory=list)  # (offset, Channel), re-encoded segments only


def _decompress_chunk(chunk: Chunk) -> bytes:
    """A chunk's records, decompressed as mcap's breakup_chunk does it, CRC checked."""
    if chunk.compression == "zstd":
        data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
    elif chunk.compression == "lz4":
        try:
            import lz4.frame
        except ImportError:
            raise UnsupportedCompressionError("lz4") from None
        data = lz4.frame.decompress(chunk.data)
    else:
        data = chunk.data
    if chunk.uncompressed_crc != 0:
        crc = zlib.crc32(data)
        if crc != chunk.uncompressed_crc:
            raise CRCValidationError(expected=chunk.uncompressed_crc, actual=crc, record=chunk)
    return data


def _decompress_chunks(chunks, capacity: int) -> tuple[np.ndarray, list, Exception | None]:
    """The records of each chunk (`_decompress_chunk`), laid end to end in one buffer of about
    `capacity` bytes: (buffer, views, error): views[k] is chunk k's part, for every chunk
    before the first that fails to decompress or to match its CRC; error is that failure (None
    if none fails). The compressed data of each chunk is dropped once used."""
    try:  # not touched yet: a wrong size in a damaged header costs nothing
        out = np.empty(capacity, np.uint8)
    except (MemoryError, ValueError):
        out = np.empty(0, np.uint8)
    spans, at, error = [], 0, None
    for chunk in chunks:
        try:
            data = _decompress_chunk(chunk)
        except Exception as exc:  # noqa: BLE001 - the caller raises it, or cuts the file here
            error = exc
            break
        chunk.data = None
        size = len(data)
        if at + size > len(out):
            grown = np.empty(max(2 * len(out), at + size), np.uint8)
            grown[:at] = out[:at]
            out = grown
        out[at:at + size] = np.frombuffer(data, np.uint8)
        spans.append((at, size))
        at += size
    out = out[:at]
    whole = memoryview(out)
    return out, [whole[a:a + n] for a, n in spans], error


def _byte_rows(buf: np.ndarray, size: int) -> np.ndarray:
    """A view of buf with one `size`-byte item per byte offset: item p is buf[p:p + size]."""
    return np.ndarray(shape=(len(buf) - size + 1,), dtype=np.dtype(f"V{size}"), buffer=buf,
                      strides=(1,))


def _walked_offsets(data: bytes) -> np.ndarray:
    """Candidate message offsets of a chunk without a message index: a walk over the record
    headers (checked afterwards like an index)."""
    offsets, pos, size, unpack = [], 0, len(data), _RECORD_HEAD.unpack_from
    while pos + 9 <= size:
        opcode, length = unpack(data, pos)
        if opcode == _OP_MESSAGE:
            offsets.append(pos)
        pos += 9 + length
    return np.array(offsets, np.uint64)


def _encode_message(message: Message) -> bytes:
    return _MESSAGE_HEAD.pack(Opcode.MESSAGE, _MESSAGE_FIXED + len(message.data),
                              message.channel_id, message.sequence, message.log_time,
                              message.publish_time) + message.data


def _reencoded(records) -> _Segment:
    """A segment of the messages and channels mcap parsed, exact offsets."""
    parts, offsets, events, size = [], [], [], 0
    for record in records:
        if isinstance(record, Message):
            part = _encode_message(record)
            offsets.append(size)
            parts.append(part)
            size += len(part)
        elif isinstance(record, Channel):
            events.append((size, record))  # for the messages from here on
    return _Segment(b"".join(parts), None, [np.array(offsets, np.uint64)], events=events)


def _demote(segment: _Segment) -> _Segment:
    """The next, slower and surer, way to read a segment whose candidate offsets failed."""
    if segment.chunk is None:
        raise AssertionError("a re-encoded segment failed its own check")
    if not segment.walked:
        return _Segment(segment.data, segment.chunk, [_walked_offsets(segment.data)], True)
    # The records exactly as mcap reads them, from the chunk's decompressed (CRC checked) data.
    records = bytes(segment.data)
    plain = Chunk(compression="", data=records, message_start_time=0, message_end_time=0,
                  uncompressed_crc=0, uncompressed_size=len(records))
    return _reencoded(breakup_chunk(plain, validate_crc=False))


def _parse_gap(data: bytes, start: int, stop: int) -> list | None:
    """The non-message records of data[start:stop], read as breakup_chunk reads them: their
    channels as [(offset, Channel)]; None if that is not exactly what the gap holds."""
    reader = _BufReader(data, start)
    stream = ReadDataStream(reader)
    found = []
    try:
        while reader.pos < stop:
            at = reader.pos
            opcode = stream.read1()
            length = stream.read8()
            if opcode == Opcode.CHANNEL:
                found.append((at, Channel.read(stream)))
            elif opcode == Opcode.SCHEMA:
                Schema.read(stream)
            elif opcode == Opcode.MESSAGE:
                return None  # a message no candidate offset names
            else:
                stream.read(length)
    except Exception:  # noqa: BLE001 - breakup_chunk, which reads the chunk next, raises
        return None
    return found if reader.pos == stop else None


class _Located(NamedTuple):
    """The message records of a list of segments, in file order."""

    buf: np.ndarray  # uint8: the segments' bytes, concatenated
    pos: np.ndarray  # offset of each message record in buf (int32 below 2 GiB, else int64)
    length: np.ndarray  # record length (22 + data length), same dtype
    channel_id: np.ndarray  # intp
    log_time: np.ndarray  # uint64
    bases: list[int]  # offset of each segment in buf, and the total
    events: list[list]  # per segment: its channel records [(offset in buf, Channel)]


def _locate(segments: list[_Segment],
            buf: np.ndarray | None = None) -> tuple[_Located, set[int]]:
    """Messages of every segment, from the candidate offsets, checked; and the indices of the
    segments whose candidates do not describe them exactly (then the result is not valid).
    `buf`: the segments' bytes end to end, if they already are (else they are joined)."""
    sizes = [len(s.data) for s in segments]
    bases = [0]
    for size in sizes:
        bases.append(bases[-1] + size)
    total = bases[-1]
    if buf is None:
        buf = np.frombuffer(b"".join(s.data for s in segments), np.uint8)
    bad: set[int] = set()
    # Candidates are only candidates: a wrong one, or a missing one, fails the check below.
    offset_t = np.int32 if total < 2**31 - 2**16 else np.int64  # half the memory traffic
    parts = [hints.astype(offset_t) + offset_t(bases[k])
             for k, segment in enumerate(segments) for hints in segment.hints if len(hints)]
    pos = np.concatenate(parts) if parts else np.zeros(0, offset_t)
    pos.sort(kind="stable")  # a few sorted runs: one per channel and chunk
    pos = pos[np.searchsorted(pos, 0):np.searchsorted(pos, total)]
    if len(pos) > 1:
        repeated = pos[1:] == pos[:-1]
        if repeated.any():
            pos = pos[np.concatenate(([True], ~repeated))]
    n = len(pos)
    bounds = np.searchsorted(pos, bases).tolist()  # segment k: pos[bounds[k]:bounds[k + 1]]
    seg_end = np.repeat(np.array(bases[1:], offset_t), np.diff(bounds))
    if n and total >= _HEAD.itemsize:
        at = pos if pos[-1] <= total - _HEAD.itemsize else np.minimum(pos, total - _HEAD.itemsize)
        heads = _byte_rows(buf, _HEAD.itemsize)[at].view(_HEAD)
        opcode, length = heads["opcode"], heads["length"]
        log_time = np.ascontiguousarray(heads["log_time"])
        channel_id = heads["channel_id"].astype(np.intp)
    else:
        opcode, length = np.zeros(n, np.uint8), np.zeros(n, np.uint64)
        log_time, channel_id = np.zeros(n, np.uint64), np.zeros(n, np.intp)
    room = seg_end - pos - 9  # bytes from the record's body to the end of its segment
    valid = ((room >= _MESSAGE_FIXED) & (opcode == _OP_MESSAGE) & (length >= _MESSAGE_FIXED)
             & (length <= room.astype(np.uint64)))
    if not valid.all():
        bad.update(np.unique(np.searchsorted(bounds, np.flatnonzero(~valid), side="right")
                             - 1).tolist())
    length = length.astype(offset_t)  # valid lengths fit: below the segment's size
    events: list[list] = [[(bases[k] + p, c) for p, c in s.events] for k, s in
                          enumerate(segments)]
    located = _Located(buf, pos, length, channel_id, log_time, bases, events)
    if bad:
        return located, bad
    # Every byte between messages (or before the first, after the last) must belong to
    # non-message records, read as breakup_chunk reads them.
    ends = pos + 9 + length
    gaps = []
    mismatch = np.flatnonzero(ends[:-1] != pos[1:])
    for i, k in zip(mismatch.tolist(),
                    (np.searchsorted(bounds, mismatch, side="right") - 1).tolist()):
        if i + 1 < bounds[k + 1]:  # the next message is in the same segment
            if ends[i] > pos[i + 1]:
                bad.add(k)
            else:
                gaps.append((int(ends[i]), int(pos[i + 1]), k))
    for k in range(len(segments)):
        first, stop = bounds[k], bounds[k + 1]
        if first == stop:
            if sizes[k]:
                gaps.append((bases[k], bases[k + 1], k))
            continue
        if pos[first] > bases[k]:
            gaps.append((bases[k], int(pos[first]), k))
        if ends[stop - 1] < bases[k + 1]:
            gaps.append((int(ends[stop - 1]), bases[k + 1], k))
    for start, stop, k in sorted(gaps):
        segment = segments[k]
        found = None if segment.chunk is None else _parse_gap(segment.data, start - bases[k],
                                                              stop - bases[k])
        if found is None:
            bad.add(k)
        else:
            located.events[k].extend((bases[k] + p, c) for p, c in found)
    return located, bad


class _DeviceIndex:
    """Device indices, one per distinct (device, driver, kind) of the raw channels."""

    def __init__(self) -> None:
        self._index: dict[tuple[str, str, str], int] = {}

    def of(self, channel: Channel) -> int:
        if not _is_raw_channel(channel):
            return -1
        key = (channel.topic[len("raw/"):], channel.metadata.get("driver", ""),
               _KIND_BY_ENCODING[channel.message_encoding])
        return self._index.setdefault(key, len(self._index))

    def lists(self) -> tuple[list[str], list[str], list[str]]:
        keys = list(self._index)
        return [k[0] for k in keys], [k[1] for k in keys], [k[2] for k in keys]


def _arrays(located: _Located, device: np.ndarray, index: _DeviceIndex, truncated: bool,
            chunk_starts: list[int] | None = None) -> RawArrays:
    """Keep the raw messages (device >= 0), order them as records() does, gather the data.
    `chunk_starts`: the start times the chunk indexes state (complete files: the heap order)."""
    keep = device >= 0
    chosen = None if keep.all() else np.flatnonzero(keep)  # records in file order
    log_time = located.log_time if chosen is None else located.log_time[chosen]
    if len(log_time) and int(log_time.max()) > _INT64_MAX:
        raise OverflowError("a log time does not fit in int64")
    order = None
    if chunk_starts is not None:
        kept = located.pos if chosen is None else located.pos[chosen]
        if _late_chunk_start(kept, log_time, located.bases, chunk_starts):
            order = _heap_order(kept, log_time, located.bases, chunk_starts)
    log_time = np.ascontiguousarray(log_time).view(np.int64)  # all below 2**63
    if order is None and len(log_time) > 1 and not (log_time[1:] >= log_time[:-1]).all():
        order = np.argsort(log_time, kind="stable")  # equal times keep file order
    if order is not None:
        log_time = log_time[order]
        chosen = order if chosen is None else chosen[order]
    if chosen is None:
        starts, sizes = located.pos + 0, located.length + 0
    else:
        starts, sizes, device = located.pos[chosen], located.length[chosen], device[chosen]
    starts += 9 + _MESSAGE_FIXED  # where each message's data starts in buf
    sizes -= _MESSAGE_FIXED
    end = np.cumsum(sizes, dtype=np.int64)
    devices, drivers, kinds = index.lists()
    _check_can(located.buf, starts, sizes, device, kinds)
    data = _gather(located.buf, starts, sizes, end)
    return RawArrays(devices, drivers, kinds, log_time, device.astype(np.int16, copy=False),
                     data, end, truncated)


def _late_chunk_start(pos, log_time, bases: list[int], chunk_starts: list[int]) -> bool:
    """Whether a chunk index states a start time later than the first raw message of its
    chunk (segment k = chunk k). Without one, mcap's heap merge is a stable sort by log time;
    with one it yields that chunk late, out of log-time order."""
    first = np.searchsorted(pos, bases)
    filled = np.flatnonzero(first[:-1] < first[1:])
    if not len(filled):
        return False
    earliest = np.minimum.reduceat(log_time, first[filled])
    return bool((earliest < np.array(chunk_starts, np.uint64)[filled]).any())


def _heap_order(pos, log_time, bases: list[int], chunk_starts: list[int]) -> np.ndarray:
    """The order of SeekingReader.iter_messages(log_time_order=True), replayed: a heap of the
    chunk indexes keyed (stated start time, chunk offset) and of the messages of the chunks
    opened so far keyed (log time, chunk offset, position in chunk), as mcap compares them."""
    first = np.searchsorted(pos, bases).tolist()
    times = log_time.tolist()
    heap = [(int(t), k, -1) for k, t in enumerate(chunk_starts)]
    heapq.heapify(heap)
    order = []
    while heap:
        _, k, i = heapq.heappop(heap)
        if i < 0:
            for j in range(first[k], first[k + 1]):
                heapq.heappush(heap, (times[j], k, j))
        else:
            order.append(i)
    return np.array(order, np.int64)


def _check_can(buf: np.ndarray, starts, sizes, device, kinds: list[str]) -> None:
    """records() parses every CAN message (unpack_can); raise its ValueError at the first bad."""
    can = np.array([k == "can" for k in kinds] + [False], bool)[device]
    if not can.any():
        return
    where = np.flatnonzero(can)
    size = sizes[where]
    at = np.minimum(starts[where], len(buf) - 1)
    flags = buf[np.minimum(at + 4, len(buf) - 1)]
    length = buf[np.minimum(at + 5, len(buf) - 1)].astype(np.int64)
    expected = np.where(flags & FLAG_REMOTE, 0, length)
    wrong = (size < _CAN_HEADER.size) | (size - _CAN_HEADER.size != expected)
    if wrong.any():
        i = int(where[np.argmax(wrong)])
        payload = buf[starts[i]:starts[i] + sizes[i]].tobytes()
        unpack_can(payload)  # raises its ValueError
        raise AssertionError("unpack_can accepted a message the bulk check refused")


def _gather(buf: np.ndarray, starts, sizes, end) -> bytes:
    """buf[starts[i]:starts[i] + sizes[i]] for every i, concatenated."""
    n = len(sizes)
    total = int(end[-1]) if n else 0
    if total == 0:
        return b""
    out = np.empty(total, np.uint8)
    dest = end - sizes
    biggest = int(sizes.max())
    key = sizes.astype(np.uint8 if biggest < 2**8 else np.uint16) if biggest < 2**16 else sizes
    order = np.argsort(key, kind="stable")  # a radix sort for small sizes
    ordered = sizes[order]
    cuts = (np.flatnonzero(ordered[1:] != ordered[:-1]) + 1).tolist()
    few = []
    for lo, hi in zip([0] + cuts, cuts + [n]):
        size = int(ordered[lo])
        if size == 0:
            continue
        members = order[lo:hi]
        if hi - lo < 16:
            few.append(members)
            continue
        # One `size`-byte item per byte offset on both sides: one copy per message.
        _byte_rows(out, size)[dest[members]] = _byte_rows(buf, size)[starts[members]]
    if few:
        members = np.concatenate(few)
        out_view, buf_view = memoryview(out), memoryview(buf)
        for d, s, size in zip(dest[members].tolist(), starts[members].tolist(),
                              sizes[members].tolist()):
            out_view[d:d + size] = buf_view[s:s + size]
    return out.tobytes()


def _read_message_index(f, offset: int) -> np.ndarray:
    """Candidate message offsets from the message index record at `offset` (empty if none)."""
    f.seek(offset)
    head = f.read(15)
    if len(head) < 15 or head[0] != Opcode.MESSAGE_INDEX:
        return np.zeros(0, np.uint64)
    size = struct.unpack_from("<I", head, 11)[0] // 16 * 16
    entries = f.read(size)
    return np.frombuffer(entries, "<u8", count=len(entries) // 16 * 2)[1::2]


def _indexed_arrays(path: Path) -> RawArrays:
    """record_arrays() of a complete file: the chunks _indexed_messages reads."""
    with open(path, "rb") as f:
        summary = SeekingReader(f).get_summary()
        if summary is None or not summary.chunk_indexes:
            return _scanned_arrays(path)  # the file changed since read_capture
        channels = summary.channels
        index = _DeviceIndex()
        for channel in channels.values():
            index.of(channel)
        topics = {c.topic for c in channels.values() if _is_raw_channel(c)}
        # The chunks SeekingReader.iter_messages(topics) reads (mcap's _chunks_matching_topics)
        # in file order, which is its order among equal log times.
        wanted = [ci for ci in summary.chunk_indexes if topics and (
            not ci.message_index_offsets
            or any(channels[cid].topic in topics for cid in ci.message_index_offsets))]
        wanted.sort(key=lambda ci: ci.chunk_start_offset)
        chunks, hints = [], []

        def read_chunks():
            for ci in wanted:
                f.seek(ci.chunk_start_offset + 1 + 8)
                chunk = Chunk.read(ReadDataStream(f))
                hints.append([_read_message_index(f, offset)
                              for offset in ci.message_index_offsets.values()])
                chunks.append(chunk)
                yield chunk

        buf, views, error = _decompress_chunks(read_chunks(),
                                               sum(ci.uncompressed_size for ci in wanted))
    if error is not None:
        raise error
    segments = [_Segment(view, chunk, hint) if hint else
                _Segment(view, chunk, [_walked_offsets(view)], True)
                for view, chunk, hint in zip(views, chunks, hints)]
    while True:
        located, bad = _locate(segments, buf)
        if not bad:
            break
        for k in bad:
            segments[k] = _demote(segments[k])  # raises what SeekingReader would raise
        if any(s.chunk is None for s in segments):
            buf = None  # no longer the segments end to end
    size = max([int(located.channel_id.max()) if len(located.pos) else 0, *channels]) + 1
    table = np.full(size, -1, np.int16)
    unknown = np.ones(size, bool)
    for cid, channel in channels.items():
        table[cid] = index.of(channel)
        unknown[cid] = False
    if unknown[located.channel_id].any():
        cid = int(located.channel_id[np.argmax(unknown[located.channel_id])])
        raise McapError(f"no channel record found with id {cid}")
    return _arrays(located, table[located.channel_id], index, truncated=False,
                   chunk_starts=[ci.message_start_time for ci in wanted])


def _stream_items(buf: bytes) -> tuple[list, Any]:
    """The top-level records of a file in memory as `_scan` reads them (mcap's StreamReader
    through _WholeReads, CRCs checked), stopping where it stops: [("channel", Channel) or
    ("segment", _Segment)], and how it ended: None at the footer and closing magic, "damaged"
    at a record _scan treats as the cut, or the exception it would raise."""
    reader = _BufReader(buf)
    stream = ReadDataStream(_WholeReads(reader))
    items: list = []
    last_chunk = None
    try:
        read_magic(stream)
        while True:
            before = stream.count
            opcode = stream.read1()
            length = stream.read8()
            if length > _RECORD_SIZE_LIMIT:
                raise RecordLengthLimitExceeded(opcode, length, _RECORD_SIZE_LIMIT)
            count = stream.count
            if opcode == Opcode.MESSAGE_INDEX:  # as MessageIndex.read, without its tuples
                stream.read2()
                size = stream.read4()
                record = np.frombuffer(stream.read(-(-size // 16) * 16), "<u8")[1::2]
            elif opcode == Opcode.MESSAGE:
                record = Message.read(stream, length)
            elif opcode in _RECORD_READERS:
                record = _RECORD_READERS[opcode](stream)
                if isinstance(record, Chunk):  # its data as a view of buf, not a copy
                    record.data = memoryview(buf)[reader.pos - len(record.data):reader.pos]
            else:
                stream.read(length)
                record = None
            if isinstance(record, DataEnd) and record.data_section_crc != 0:
                crc = zlib.crc32(memoryview(buf)[:before])
                if crc != record.data_section_crc:
                    raise CRCValidationError(expected=record.data_section_crc, actual=crc,
                                             record=record)
            padding = length - (stream.count - count)
            if padding > 0:
                stream.read(padding)
            if isinstance(record, Chunk):  # decompressed afterwards, cut there if it fails
                last_chunk = _Segment(None, record)
                items.append(("segment", last_chunk))
            elif isinstance(record, np.ndarray):
                if last_chunk is not None:
                    last_chunk.hints.append(record)
            elif isinstance(record, Channel):
                items.append(("channel", record))
            elif isinstance(record, Message):
                items.append(("segment", _reencoded([record])))
            elif isinstance(record, Footer):
                read_magic(stream)
                return items, None
    except _DAMAGED_TAIL:
        return items, "damaged"
    except Exception as exc:  # noqa: BLE001 - raised later, unless a damaged chunk comes first
        return items, exc


def _scanned_arrays(path: Path) -> RawArrays:
    """record_arrays() of a file without a summary (truncated, still open): what _scan takes."""
    with open(path, "rb") as f:
        buf = f.read()
    if not MCAP_MAGIC.startswith(buf[:len(MCAP_MAGIC)].rstrip(b"\0")):
        raise ValueError(f"{path} is not an MCAP file")
    items, ending = _stream_items(buf)
    del buf
    at = [i for i, item in enumerate(items) if item[0] == "segment" and item[1].chunk is not None]
    records, views, error = _decompress_chunks(
        [items[i][1].chunk for i in at], sum(items[i][1].chunk.uncompressed_size for i in at))
    for i, view in zip(at, views):
        segment = items[i][1]
        segment.data = view
        if not segment.hints:  # no message index after it (cut there)
            segment.hints, segment.walked = [_walked_offsets(view)], True
    if error is not None:  # _scan stops (or raises) at this chunk
        del items[at[len(views)]:]
        ending = "damaged" if isinstance(error, _DAMAGED_TAIL) else error
    while True:
        where = [i for i, item in enumerate(items) if item[0] == "segment"]
        segments = [items[i][1] for i in where]
        end_to_end = all(s.chunk is not None for s in segments)
        located, bad = _locate(segments, records if end_to_end else None)
        if not bad:
            break
        for k in sorted(bad):
            try:
                items[where[k]] = ("segment", _demote(items[where[k]][1]))
            except Exception as exc:  # noqa: BLE001 - _scan stops (or raises) at this chunk
                del items[where[k]:]
                ending = "damaged" if isinstance(exc, _DAMAGED_TAIL) else exc
                break
    if isinstance(ending, Exception):
        raise ending
    # Channel records in file order, each applying to the messages after it (as _take does).
    events, k = [], 0
    for item in items:
        if item[0] == "channel":
            events.append((located.bases[k], item[1]))
        else:
            events.extend(located.events[k])
            k += 1
    final: dict[int, Channel] = {}
    for _, channel in events:
        final[channel.id] = channel
    index = _DeviceIndex()
    for channel in final.values():
        index.of(channel)
    pos, channel_id = located.pos, located.channel_id
    size = max([int(channel_id.max()) if len(pos) else 0] + [c.id for _, c in events]) + 1
    table = np.full(size, -1, np.int16)
    device = np.full(len(pos), -1, np.int16)
    done = 0
    for at, channel in events:
        upto = int(np.searchsorted(pos, at, side="left"))
        if upto > done:
            device[done:upto] = table[channel_id[done:upto]]
            done = upto
        table[channel.id] = index.of(channel)
    device[done:] = table[channel_id[done:]]
    return _arrays(located, device, index, truncated=ending is not None)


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
