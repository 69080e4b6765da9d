"""MCAP files in rosbag2's layout: writing (crash tolerant), reading (also after a crash), recovery.

Layout (what ``ros2 bag record -s mcap`` writes, read by ``ros2 bag``, Foxglove, ``rosbags``, ``mcap_ros2``):
profile ``ros2``; one schema per message type, named ``pkg/msg/Type``, encoding ``ros2msg``, data = the
concatenated ``.msg`` definitions (:func:`~inf3dp_ros.ros_io.msgdefs.message_definition`); one channel per
topic with message encoding ``cdr`` and metadata ``offered_qos_profiles`` (YAML) and ``topic_type_hash``;
messages are the CDR bytes exactly as received; a ``rosbag2`` metadata record on close.

Crash tolerance: the file is written unbuffered and the open chunk is closed (compressed and written) when it
reaches ``chunk_size`` bytes or ``flush_interval_s`` seconds after its first message, whichever comes first.
After a crash (``kill -9``, power is another matter) every closed chunk is intact: :func:`read_messages` reads
them (streaming, without the summary) and :func:`recover` rewrites them into a finalised file.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from ..errors import InputError
from .msgdefs import message_definition, normalize_type, type_hash

_INT32_MAX = 2147483647
_UINT32_MAX = 4294967295


@dataclass(frozen=True)
class QosSpec:
    """Offered QoS of a topic, as rosbag2 stores it (``offered_qos_profiles``)."""

    reliability: Literal["reliable", "best_effort"] = "reliable"
    durability: Literal["volatile", "transient_local"] = "volatile"
    history: Literal["keep_last", "keep_all"] = "keep_last"
    depth: int = 10

    def to_yaml(self) -> str:
        inf = f"\n    sec: {_INT32_MAX}\n    nsec: {_UINT32_MAX}"
        return (
            f"- history: {self.history}\n"
            f"  depth: {int(self.depth)}\n"
            f"  reliability: {self.reliability}\n"
            f"  durability: {self.durability}\n"
            f"  deadline:{inf}\n"
            f"  lifespan:{inf}\n"
            f"  liveliness: automatic\n"
            f"  liveliness_lease_duration:{inf}\n"
            f"  avoid_ros_namespace_conventions: false\n"
        )

    @classmethod
    def from_yaml(cls, text: str) -> QosSpec:
        """Parse the first profile of an ``offered_qos_profiles`` string (int or string enums)."""
        import yaml

        try:
            items = yaml.safe_load(text) or []
            d = items[0] if isinstance(items, list) and items else {}
        except Exception:
            d = {}
        rel = d.get("reliability", "reliable")
        dur = d.get("durability", "volatile")
        # rosbag2 (Humble) wrote the rmw enum integers: reliability 1 reliable / 2 best effort,
        # durability 1 transient local / 2 volatile.
        if isinstance(rel, int):
            rel = "best_effort" if rel == 2 else "reliable"
        if isinstance(dur, int):
            dur = "transient_local" if dur == 1 else "volatile"
        rel = "best_effort" if str(rel).lower() == "best_effort" else "reliable"
        dur = "transient_local" if str(dur).lower() == "transient_local" else "volatile"
        depth = d.get("depth", 10)
        return cls(reliability=rel, durability=dur, depth=int(depth) if isinstance(depth, int) and depth > 0 else 10)


class _WriteThrough:
    """A write-only file object that hands every write to the OS at once (no user-space buffer)."""

    def __init__(self, path: Path):
        import os

        self._os = os
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0

    def write(self, data) -> int:
        mv = memoryview(data)
        n = 0
        while n < len(mv):
            n += self._os.write(self._fd, mv[n:])
        self._pos += n
        return n

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self._fd >= 0:
            self._os.close(self._fd)
            self._fd = -1


@dataclass
class TopicStats:
    type_name: str
    count: int = 0
    first_ns: int = 0
    last_ns: int = 0
    bytes: int = 0


class BagWriter:
    """Write ROS 2 CDR messages to an MCAP file in rosbag2's layout.

    ``chunk_size`` (bytes) and ``flush_interval_s`` bound what a crash can lose; ``compression`` is
    ``"zstd"``, ``"lz4"`` or ``"none"``.
    """

    def __init__(self, path: str | Path, *, chunk_size: int = 256 * 1024,
                 compression: Literal["zstd", "lz4", "none"] = "zstd", flush_interval_s: float = 0.5):
        from mcap.writer import CompressionType, Writer

        if chunk_size <= 0 or not flush_interval_s > 0:
            raise InputError("chunk_size and flush_interval_s must be positive")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in comp:
            raise InputError(f"unknown compression {compression!r} (zstd, lz4, none)")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._f = _WriteThrough(self.path)  # unbuffered: closed chunks reach the OS at once
        self._w = Writer(self._f, chunk_size=chunk_size, compression=comp[compression])
        self._w.start(profile="ros2", library="inf3dp_ros recorder (rosbag2 mcap layout)")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.stats: dict[str, TopicStats] = {}
        self._flush_interval = float(flush_interval_s)
        self._chunk_opened: float | None = None
        self._closed = False
        self.bytes_in = 0

    def add_topic(self, topic: str, type_name: str, qos: QosSpec | None = None) -> int:
        """Register a topic (idempotent); returns its channel id."""
        if topic in self._channels:
            return self._channels[topic]
        type_name = normalize_type(type_name)
        if type_name not in self._schemas:
            self._schemas[type_name] = self._w.register_schema(
                name=type_name, encoding="ros2msg", data=message_definition(type_name).encode())
        meta = {"offered_qos_profiles": (qos or QosSpec()).to_yaml()}
        h = type_hash(type_name)
        if h:
            meta["topic_type_hash"] = h
        cid = self._w.register_channel(topic=topic, message_encoding="cdr",
                                       schema_id=self._schemas[type_name], metadata=meta)
        self._channels[topic] = cid
        self.stats[topic] = TopicStats(type_name)
        return cid

    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Append one CDR-serialised message of a registered topic."""
        if self._closed:
            raise InputError(f"{self.path} is already closed")
        cid = self._channels[topic]
        st = self.stats[topic]
        self._w.add_message(channel_id=cid, log_time=int(log_time_ns), data=bytes(data),
                            publish_time=int(publish_time_ns if publish_time_ns is not None else log_time_ns),
                            sequence=st.count)
        if st.count == 0:
            st.first_ns = int(log_time_ns)
        st.count += 1
        st.last_ns = int(log_time_ns)
        st.bytes += len(data)
        self.bytes_in += len(data)
        now = time.monotonic()
        if self._chunk_opened is None:
            self._chunk_opened = now
        elif now - self._chunk_opened >= self._flush_interval:
            self.flush()

    def flush(self) -> None:
        """Close the open chunk (compress and write it) so that it survives a crash."""
        if self._closed:
            return
        fin = getattr(self._w, "_Writer__finalize_chunk", None)
        if fin is not None:
            fin()
        self._chunk_opened = None

    def maybe_flush(self) -> None:
        """Call periodically: closes the open chunk once it is ``flush_interval_s`` old."""
        if self._chunk_opened is not None and time.monotonic() - self._chunk_opened >= self._flush_interval:
            self.flush()

    def close(self) -> None:
        """Finalise the file (summary, indexes, footer). Idempotent."""
        if self._closed:
            return
        try:
            self._w.add_metadata("rosbag2", {"serialized_metadata": self._rosbag2_metadata()})
            self._w.finish()
        finally:
            self._closed = True
            self._f.close()

    @property
    def closed(self) -> bool:
        return self._closed

    def _rosbag2_metadata(self) -> str:
        firsts = [s.first_ns for s in self.stats.values() if s.count]
        lasts = [s.last_ns for s in self.stats.values() if s.count]
        start = min(firsts) if firsts else 0
        dur = (max(lasts) - start) if lasts else 0
        lines = [
            "rosbag2_bagfile_information:",
            "  version: 9",
            "  storage_identifier: mcap",
            f"  duration:\n    nanoseconds: {dur}",
            f"  starting_time:\n    nanoseconds_since_epoch: {start}",
            f"  message_count: {sum(s.count for s in self.stats.values())}",
            "  topics_with_message_count:",
        ]
        for topic, s in self.stats.items():
            lines += [
                "    - topic_metadata:",
                f"        name: {topic}",
                f"        type: {s.type_name}",
                "        serialization_format: cdr",
                f"        type_description_hash: {type_hash(s.type_name)}",
                f"      message_count: {s.count}",
            ]
        return "\n".join(lines) + "\n"

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


@dataclass
class RawMessage:
    topic: str
    type_name: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes
    qos: str = ""  # offered_qos_profiles YAML of the channel


@dataclass
class BagSummary:
    """What :func:`scan` found in a file."""

    path: str
    finalised: bool  # the file has its footer (closed cleanly)
    truncated: bool  # reading stopped at an incomplete record (crash)
    topics: dict[str, TopicStats] = field(default_factory=dict)
    error: str = ""

    @property
    def message_count(self) -> int:
        return sum(t.count for t in self.topics.values())


def is_finalised(path: str | Path) -> bool:
    """True if ``path`` ends with an MCAP footer and magic (written by a clean close)."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            f.seek(0, 2)
            if f.tell() < 8 + 37:
                return False
            f.seek(-8, 2)
            return f.read(8) == b"\x89MCAP0\r\n"
    except OSError:
        return False


def read_messages(path: str | Path, topics: list[str] | None = None,
                  _status: dict | None = None) -> Iterator[RawMessage]:
    """All complete messages of an MCAP file in file order (also after a crash: stops at the first incomplete
    record). ``topics`` restricts the output to those topics."""
    from mcap.records import Channel, Chunk, Message, Schema
    from mcap.stream_reader import StreamReader

    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: no such file")
    want = set(topics) if topics else None
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    status = _status if _status is not None else {}
    status.update(truncated=False, error="")
    with open(p, "rb") as f:
        reader = StreamReader(f, skip_magic=False, emit_chunks=False)
        it = iter(reader.records)
        while True:
            try:
                rec = next(it)
            except StopIteration:
                break
            except Exception as e:  # truncated / corrupt tail after a crash
                status.update(truncated=True, error=f"{type(e).__name__}: {e}")
                break
            if isinstance(rec, Schema):
                schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                channels[rec.id] = rec
            elif isinstance(rec, Message):
                ch = channels.get(rec.channel_id)
                if ch is None or (want is not None and ch.topic not in want):
                    continue
                sc = schemas.get(ch.schema_id)
                yield RawMessage(ch.topic, sc.name if sc else "", rec.log_time, rec.publish_time, rec.data,
                                 ch.metadata.get("offered_qos_profiles", ""))
            elif isinstance(rec, Chunk):  # not emitted with emit_chunks=False
                continue


def scan(path: str | Path) -> BagSummary:
    """Per-topic counts and times of a file, finalised or not."""
    status: dict = {}
    topics: dict[str, TopicStats] = {}
    for m in read_messages(path, _status=status):
        st = topics.get(m.topic)
        if st is None:
            st = topics[m.topic] = TopicStats(m.type_name, 0, m.log_time_ns, m.log_time_ns, 0)
        st.count += 1
        st.last_ns = m.log_time_ns
        st.bytes += len(m.data)
    return BagSummary(str(path), is_finalised(path), bool(status.get("truncated")), topics,
                      status.get("error", ""))


def recover(src: str | Path, dst: str | Path) -> BagSummary:
    """Rewrite every complete message of ``src`` (e.g. left by a crash) into a finalised file ``dst``."""
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise InputError("recover: the output must be a different file")
    tmp = dst.with_name(f".{dst.name}.part")
    w = BagWriter(tmp, flush_interval_s=3600.0, chunk_size=4 * 1024 * 1024)
    try:
        for m in read_messages(src):
            w.add_topic(m.topic, m.type_name, QosSpec.from_yaml(m.qos) if m.qos else None)
            w.write(m.topic, m.data, m.log_time_ns, m.publish_time_ns)
    finally:
        w.close()
    tmp.replace(dst)
    return scan(dst)
