"""The recorder's core: bus samples to MCAP, unchanged, with their protobuf schemas; and `recover`.

Each sample's bytes are written as they came. Channels are per (key, type): topic = the Zenoh key,
message encoding "protobuf", schema = the type's FileDescriptorSet (MCAP's protobuf profile), so any
MCAP tool can decode them. Log time = receive time (wall clock, ns); publish time = the header's sim
time (a Foxglove message's timestamp); except for a sample that came from its publisher's cache (see
services/bus/pubsub.py): one published before `history_from_ns` (what a restarted recorder fetches),
received more than `late_ns` (default 500 ms) after it was published, or published before one of its
source (key and `header.source`) already recorded (both: what Zenoh fetched again after a gap, e.g.
while the router was down): its log time is the header's wall time, when it was
published, so readers that sort by log time put it where it belongs; those are counted in
`counts.from_history`. Cached samples can come twice (the subscription's history and a later sweep,
`write_cached`): one published before `history_from_ns` + `sweep_window_ns` is written once. A sample that fails the contract (does not decode, wrong type
on its key, unknown key) is still kept, raw, on a channel of its own with no schema, message encoding
"application/octet-stream" and metadata `irmpc.rejected` = the reason; it is counted per key and
logged once per key.

Chunks are compressed (zstd); `flush()` closes the current chunk and hands it to the OS, so a
recorder that flushes every 50 ms loses at most that much when it is SIGKILLed. `recover()` writes a
valid file from the complete chunks of a file without a footer.
"""

from __future__ import annotations

import bisect
import functools
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

from mcap.records import Channel, DataEnd, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from schemas import codec
from schemas.errors import SchemaError
from schemas.registry import topic_for_key
from services.bus.errors import BusError
from services.bus.pubsub import BadInput

log = logging.getLogger("irmpc.recorder")

PROFILE = ""  # no ROS profile; channels say "protobuf" themselves
REJECTED_ENCODING = "application/octet-stream"
SWEEP_WINDOW_NS = 3_000_000_000
"""A history sweep may fill in samples published up to this long after `history_from_ns` (Zenoh can
lose a few at the seam of history and live samples) [ns]; those are checked against what was written."""
LATE_NS = 500_000_000
"""A sample received this long after its header's wall time came from a cache, not live [ns]."""
COMPRESSIONS = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


def segment_index(path: Path | str, first: Path | str) -> int | None:
    """Which segment of the run `first` (`run.mcap`) `path` is: 0 for `run.mcap`, n for `run.<n>.mcap`,
    None for any other file (a mended `*.recovered.mcap` included)."""
    path, first = Path(path), Path(first)
    if path.parent != first.parent or path.suffix != first.suffix:
        return None
    if path.name == first.name:
        return 0
    stem, dot, n = path.stem.rpartition(".")
    if dot and stem == first.stem and n.isdigit() and not n.startswith("0"):
        return int(n)
    return None


def segments_of(first: Path | str) -> list[Path]:
    """The segments of the run whose first file is `first` (`run.mcap`, `run.1.mcap`, `run.2.mcap`, ...),
    those that exist, in order. A recorder whose `--out` exists writes the next one (`next_segment`), so
    a restarted recorder never overwrites what the run recorded before."""
    first = Path(first)
    if not first.parent.is_dir():
        return []
    found = [(segment_index(p, first), p) for p in first.parent.iterdir() if p.is_file()]
    return [p for n, p in sorted((n, p) for n, p in found if n is not None)]


def next_segment(first: Path | str) -> Path:
    """`first` when it does not exist, else `<stem>.<n><suffix>` for the n after the last segment."""
    first = Path(first)
    segments = segments_of(first)
    if not segments:
        return first
    n = segment_index(segments[-1], first) + 1
    return first.with_name(f"{first.stem}.{n}{first.suffix}")


@dataclass
class RecordedCounts:
    """What a recorder wrote: messages per key (good and rejected)."""

    good: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    from_history: int = 0  # published before the recorder subscribed (fetched from a cache)
    swept: int = 0  # of those, what a later history sweep filled in (see McapRecorder.write_cached)
    history_duplicates: int = 0  # cached samples that came twice (subscription and sweep), kept once

    @property
    def total(self) -> int:
        return sum(self.good.values()) + sum(self.rejected.values())


@functools.cache
def _copies(key: str) -> bool:
    """Whether `key` sends another stream's messages again (their seq numbers are that stream's)."""
    try:
        return topic_for_key(key).copies is not None
    except SchemaError:
        return False


class SeqCoverage:
    """Which `header.seq` numbers of each (key, source) a recording holds, as merged [lo, hi] runs.

    `missed()`: per (key, source), the numbers between the lowest and the highest recorded that were
    never recorded (a sample lost on the way, or not fetched again from a cache), summed; `repeats`:
    samples whose number was already recorded (a sim resumed from a checkpoint publishes a few ticks
    again; a restarted publisher counts from 0 again, which this can not tell from a repeat)."""

    def __init__(self) -> None:
        self._runs: dict[tuple[str, str], list[list[int]]] = {}
        self.repeats = 0
        self._lock = threading.Lock()  # the status thread reads while Zenoh's callbacks add

    def add(self, key: str, source: str, seq: int) -> None:
        with self._lock:
            runs = self._runs.setdefault((key, source), [])
            if runs and runs[-1][1] + 1 == seq:  # the usual case: the next one
                runs[-1][1] = seq
                return
            # runs are sorted by lo and disjoint: every run with lo <= seq is before i
            i = bisect.bisect_right(runs, [seq, math.inf])
            if i > 0 and runs[i - 1][0] <= seq <= runs[i - 1][1]:
                self.repeats += 1
                return
            if i > 0 and runs[i - 1][1] + 1 == seq:
                runs[i - 1][1] = seq
                i -= 1
            else:
                runs.insert(i, [seq, seq])
            if i + 1 < len(runs) and runs[i][1] + 1 == runs[i + 1][0]:
                runs[i][1] = runs[i + 1][1]
                del runs[i + 1]

    def missed_by_key(self) -> dict[str, int]:
        out: dict[str, int] = {}
        with self._lock:
            for (key, _), runs in self._runs.items():
                gap = sum(b[0] - a[1] - 1 for a, b in zip(runs, runs[1:], strict=False))
                if gap:
                    out[key] = out.get(key, 0) + gap
        return out

    def missed(self) -> int:
        return sum(self.missed_by_key().values())


class McapRecorder:
    """Writes bus samples to one MCAP file. Thread-safe (Zenoh callbacks come from several threads).

    Args:
        out: file path (created) or a binary stream.
        chunk_size_bytes: a chunk is closed when it reaches this size, or at `flush()`.
        compression: one of COMPRESSIONS.
        bad_input: where rejected samples are counted (a new BadInput if None).
        metadata: written as an MCAP metadata record "irmpc.recording" at the start.
        content_check: `check(key, msg) -> None | reason` for a sample that decodes (e.g.
            services.bus.validate.ContentCheck): a reason keeps it raw as rejected, out of the figures.

    `history_from_ns` (wall clock [ns], 0: off) and `late_ns`: a sample whose header says it was
    published before the first, or more than the second before it came, is logged at its publication
    time (see the module docstring).
    """

    def __init__(
        self,
        out: Path | str | BinaryIO,
        *,
        chunk_size_bytes: int = 1 << 20,
        compression: str = "zstd",
        bad_input: BadInput | None = None,
        metadata: dict[str, str] | None = None,
        content_check: Callable[[str, object], str | None] | None = None,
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
        self._content_check = content_check
        self.counts = RecordedCounts()
        self.seqs = SeqCoverage()  # the "missed" count: gaps in header.seq per key and source
        self.last_log_time_ns = 0
        self.history_from_ns = 0
        self.late_ns = LATE_NS
        self._latest_published: dict[tuple[str, str], int] = {}  # newest header wall time per (key, source)
        self.sweep_window_ns = SWEEP_WINDOW_NS
        self._history_ids: set[tuple[str, str, int, int]] = set()  # (key, source, seq, wall), see write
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

    def write(
        self, key: str, payload: bytes, encoding: object, recv_ns: int | None = None, *, swept: bool = False
    ) -> bool:
        """Record one sample; True when it passed the contract, False when kept as rejected. A cached
        sample (see the module docstring) already written is dropped (counted in
        `counts.history_duplicates`); `swept`: it came from a history sweep (`write_cached`)."""
        log_time = time.time_ns() if recv_ns is None else int(recv_ns)
        enc = str(encoding) if encoding is not None else ""
        reason: str | None = None
        publish_time = log_time
        seq = None
        published_ns, source = 0, ""
        sim_time: int | None = None
        try:
            msg = codec.decode(key, payload, enc)
            enc = codec.encoding_for(msg)  # canonical, also when the sample said just application/protobuf
            if "header" in msg.DESCRIPTOR.fields_by_name:
                seq = msg.header.seq
                published_ns, source = msg.header.wall_time_ns, msg.header.source
            sim_time = codec.sim_time_ns(msg)
            if self._content_check is not None:
                reason = self._content_check(key, msg)  # what a consumer would reject: kept raw as rejected
        except SchemaError as exc:
            reason = exc.reason
        with self._lock:
            if self._closed:
                return False
            history = False
            if published_ns > 0:
                latest = self._latest_published.get((key, source), 0)
                if (
                    published_ns < self.history_from_ns
                    or log_time - published_ns > self.late_ns
                    or published_ns < latest  # fetched again after later ones came live
                ):
                    log_time = published_ns  # from a cache: when it was sent, not when it came
                    history = True
                self._latest_published[(key, source)] = max(latest, published_ns)
                if self.history_from_ns and published_ns < self.history_from_ns + self.sweep_window_ns:
                    ident = (key, source, int(seq or 0), published_ns)
                    if ident in self._history_ids:  # a sweep and the subscription both brought it
                        self.counts.history_duplicates += 1
                        return True
                    self._history_ids.add(ident)
                    self.counts.swept += swept
            publish_time = sim_time if sim_time is not None and sim_time >= 0 else log_time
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
            if reason is None and published_ns > 0 and seq is not None and not _copies(key):
                self.seqs.add(key, source, int(seq))
            table = self.counts.good if reason is None else self.counts.rejected
            table[key] = table.get(key, 0) + 1
            self.counts.from_history += history
        if reason is not None:
            self.bad_input.record(key, reason)
        return reason is None

    def write_cached(self, key: str, payload: bytes, encoding: object, recv_ns: int | None = None) -> bool:
        """Record a sample a history sweep fetched (services.bus.fetch_history), unless this file has it
        (counted in `counts.history_duplicates`), it is not older than the newest recorded sample of its
        source (it may still come live), or it was published later than `sweep_window_ns` after
        `history_from_ns`; True when written (`counts.swept`)."""
        if not self.history_from_ns:
            return False
        try:
            msg = codec.decode(key, payload, str(encoding) if encoding is not None else "")
        except SchemaError:
            return False  # a sweep fills gaps of good samples; rejected ones come live or not at all
        if "header" not in msg.DESCRIPTOR.fields_by_name:
            return False
        h = msg.header
        if not 0 < h.wall_time_ns < self.history_from_ns + self.sweep_window_ns:
            return False
        with self._lock:
            # only what is older than its source's newest recorded sample: live samples come in order,
            # so those will not come any more; a newer one may still be on its way live
            if h.wall_time_ns >= self._latest_published.get((key, h.source), 0):
                return False
        before = self.counts.history_duplicates
        self.write(key, payload, encoding, recv_ns, swept=True)
        return self.counts.history_duplicates == before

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
