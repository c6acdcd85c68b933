"""The recorder's core: bus samples to MCAP, unchanged, with their protobuf schemas; and `recover`.

Each sample's bytes are written as they came. Channels are per (key, type): topic = the Zenoh key,
message encoding "protobuf", schema = the type's FileDescriptorSet (MCAP's protobuf profile), so any
MCAP tool can decode them. Log time = receive time (wall clock, ns); publish time = the header's sim
time (a Foxglove message's timestamp). A sample that fails the contract (does not decode, wrong type
on its key, unknown key) is still kept, raw, on a channel of its own with no schema, message encoding
"application/octet-stream" and metadata `irmpc.rejected` = the reason; it is counted per key and
logged once per key.

Chunks are compressed (zstd); `flush()` closes the current chunk and hands it to the OS, so a
recorder that flushes every 50 ms loses at most that much when it is SIGKILLed. `recover()` writes a
valid file from the complete chunks of a file without a footer.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from mcap.records import Channel, DataEnd, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from schemas import codec
from schemas.errors import SchemaError
from services.bus.errors import BusError
from services.bus.pubsub import BadInput

log = logging.getLogger("irmpc.recorder")

PROFILE = ""  # no ROS profile; channels say "protobuf" themselves
REJECTED_ENCODING = "application/octet-stream"
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


@dataclass
class RecordedCounts:
    """What a recorder wrote: messages per key (good and rejected)."""

    good: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)

    @property
    def total(self) -> int:
        return sum(self.good.values()) + sum(self.rejected.values())


class McapRecorder:
    """Writes bus samples to one MCAP file. Thread-safe (Zenoh callbacks come from several threads).

    Args:
        out: file path (created) or a binary stream.
        chunk_size_bytes: a chunk is closed when it reaches this size, or at `flush()`.
        compression: one of COMPRESSIONS.
        bad_input: where rejected samples are counted (a new BadInput if None).
        metadata: written as an MCAP metadata record "irmpc.recording" at the start.
    """

    def __init__(
        self,
        out: Path | str | BinaryIO,
        *,
        chunk_size_bytes: int = 1 << 20,
        compression: str = "zstd",
        bad_input: BadInput | None = None,
        metadata: dict[str, str] | None = None,
    ) -> None:
        if compression not in COMPRESSIONS:
            raise BusError(f"unknown compression {compression!r}; valid: {', '.join(COMPRESSIONS)}")
        if isinstance(out, str | Path):
            path = Path(out)
            path.parent.mkdir(parents=True, exist_ok=True)
            self._stream: BinaryIO = open(path, "wb")  # closed in close()
            self._owns_stream = True
        else:
            self._stream = out
            self._owns_stream = False
        self._writer = Writer(
            self._stream, chunk_size=chunk_size_bytes, compression=COMPRESSIONS[compression]
        )
        self._writer.start(profile=PROFILE, library="irmpc recorder (mcap-python)")
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str, bool], int] = {}
        self._channel_seq: dict[int, int] = {}
        self.bad_input = bad_input or BadInput(log)
        self.counts = RecordedCounts()
        self.last_log_time_ns = 0
        self._closed = False
        if metadata:
            self._writer.add_metadata("irmpc.recording", {k: str(v) for k, v in metadata.items()})

    def _schema_id(self, full_name: str) -> int:
        sid = self._schemas.get(full_name)
        if sid is None:
            data = codec.file_descriptor_set(codec.message_type(full_name))
            sid = self._writer.register_schema(name=full_name, encoding="protobuf", data=data)
            self._schemas[full_name] = sid
        return sid

    def _channel_id(self, key: str, encoding: str, rejected_reason: str | None) -> int:
        ck = (key, encoding, rejected_reason is not None)
        cid = self._channels.get(ck)
        if cid is None:
            meta = {"zenoh.encoding": encoding}
            if rejected_reason is None:
                full_name = codec.parse_encoding(encoding) or ""
                cid = self._writer.register_channel(
                    topic=key,
                    message_encoding="protobuf",
                    schema_id=self._schema_id(full_name),
                    metadata=meta,
                )
            else:
                meta["irmpc.rejected"] = rejected_reason
                cid = self._writer.register_channel(
                    topic=key, message_encoding=REJECTED_ENCODING, schema_id=0, metadata=meta
                )
            self._channels[ck] = cid
            self._channel_seq[cid] = 0
        return cid

    def write(self, key: str, payload: bytes, encoding: object, recv_ns: int | None = None) -> bool:
        """Record one sample; True when it passed the contract, False when kept as rejected."""
        log_time = time.time_ns() if recv_ns is None else int(recv_ns)
        enc = str(encoding) if encoding is not None else ""
        reason: str | None = None
        publish_time = log_time
        seq = None
        try:
            msg = codec.decode(key, payload, enc)
            enc = codec.encoding_for(msg)  # canonical, also when the sample said just application/protobuf
            t = codec.sim_time_ns(msg)
            publish_time = t if t is not None and t >= 0 else log_time
            if "header" in msg.DESCRIPTOR.fields_by_name:
                seq = msg.header.seq
        except SchemaError as exc:
            reason = exc.reason
        with self._lock:
            if self._closed:
                return False
            cid = self._channel_id(key, enc, reason)
            if seq is None:
                seq = self._channel_seq[cid]
            self._channel_seq[cid] += 1
            self._writer.add_message(
                channel_id=cid,
                log_time=log_time,
                data=bytes(payload),
                publish_time=publish_time,
                sequence=int(seq) & 0xFFFFFFFF,
            )
            self.last_log_time_ns = max(self.last_log_time_ns, log_time)
            table = self.counts.good if reason is None else self.counts.rejected
            table[key] = table.get(key, 0) + 1
        if reason is not None:
            self.bad_input.record(key, reason)
        return reason is None

    def flush(self) -> None:
        """Close the current chunk and hand everything to the OS (not fsync)."""
        with self._lock:
            if not self._closed:
                self._writer.flush()

    def close(self) -> RecordedCounts:
        """Finish the file (summary, index, footer); idempotent."""
        with self._lock:
            if self._closed:
                return self.counts
            self._closed = True
            rejected = self.bad_input.reasons()
            if rejected:
                counts = self.bad_input.counts()
                self._writer.add_metadata(
                    "irmpc.rejected", {k: f"{counts.get(k, 0)} dropped: {r}" for k, r in rejected.items()}
                )
            self._writer.finish()
            self._stream.flush()
            if self._owns_stream:
                self._stream.close()
        return self.counts

    def __enter__(self) -> McapRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class RecoverReport:
    """What `recover` got out of a damaged file."""

    messages: int
    channels: int
    schemas: int
    first_log_time_ns: int
    last_log_time_ns: int
    complete: bool  # the source had its footer (nothing was lost)
    stopped_at: str  # why reading stopped ("" when complete)


def recover(src: Path | str, dst: Path | str, *, compression: str = "zstd") -> RecoverReport:
    """Copy every complete record of `src` (e.g. a recording whose writer was SIGKILLed, so it has
    no footer) into a new, valid MCAP file `dst`: schemas, channels, messages and metadata from
    every chunk that reads back whole and passes its CRC."""
    src, dst = Path(src), Path(dst)
    if not src.is_file():
        raise FileNotFoundError(f"no such recording: {src}")
    if src.resolve() == dst.resolve():
        raise BusError("recover writes a new file: give an output path other than the input")
    schema_map: dict[int, int] = {}
    channel_map: dict[int, int] = {}
    n_messages, first, last = 0, 0, 0
    complete, stopped_at = False, ""
    with open(src, "rb") as fin, open(dst, "wb") as fout:
        writer = Writer(fout, compression=COMPRESSIONS[compression])
        writer.start(profile=PROFILE, library="irmpc record recover (mcap-python)")
        reader = StreamReader(fin, skip_magic=False, validate_crcs=True)
        try:
            for record in reader.records:
                if isinstance(record, DataEnd):
                    complete = True
                    break  # the summary section repeats what the data section had
                if isinstance(record, Schema):
                    if record.id not in schema_map:
                        schema_map[record.id] = writer.register_schema(
                            record.name, record.encoding, record.data
                        )
                elif isinstance(record, Channel):
                    if record.id not in channel_map:
                        channel_map[record.id] = writer.register_channel(
                            topic=record.topic,
                            message_encoding=record.message_encoding,
                            schema_id=schema_map.get(record.schema_id, 0),
                            metadata=dict(record.metadata),
                        )
                elif isinstance(record, Message):
                    cid = channel_map.get(record.channel_id)
                    if cid is None:
                        continue  # its channel record was lost; nothing can decode it
                    writer.add_message(
                        channel_id=cid,
                        log_time=record.log_time,
                        data=record.data,
                        publish_time=record.publish_time,
                        sequence=record.sequence,
                    )
                    n_messages += 1
                    first = record.log_time if n_messages == 1 else min(first, record.log_time)
                    last = max(last, record.log_time)
                elif isinstance(record, Metadata):
                    writer.add_metadata(record.name, dict(record.metadata))
        except Exception as exc:  # truncated or corrupt tail: keep what came before it
            stopped_at = f"{type(exc).__name__}: {exc}"
        writer.finish()
    return RecoverReport(
        messages=n_messages,
        channels=len(channel_map),
        schemas=len(schema_map),
        first_log_time_ns=first,
        last_log_time_ns=last,
        complete=complete,
        stopped_at=stopped_at,
    )
