"""Recordings in rosbag2's MCAP layout: writing (crash tolerant), reading (also after a crash), recovery.

Layout (what ``ros2 bag record -s mcap`` writes, read by ``ros2 bag``, Foxglove, ``rosbags``, ``mcap_ros2``):
a bag directory with ``metadata.yaml`` and ``<name>_0.mcap`` (or a lone ``.mcap`` file); profile ``ros2``;
one schema per message type, named ``pkg/msg/Type``, encoding ``ros2msg``, data = the concatenated ``.msg``
definitions (:func:`~inf3dp_ros.ros_io.msgdefs.message_definition`); one channel per topic with message
encoding ``cdr`` and metadata ``offered_qos_profiles`` (YAML) and ``topic_type_hash``; messages are the CDR
bytes exactly as received; a ``rosbag2`` metadata record with ``serialized_metadata``.

Crash tolerance: the open chunk is closed when it reaches ``chunk_size`` bytes or ``flush_interval_s`` seconds
after its first message; after each close the MCAP is complete (summary and footer rewritten,
:mod:`~inf3dp_ros.ros_io.mcap_write`) and then ``metadata.yaml`` rewritten (a kill between the two leaves it one chunk
behind, never ahead), so after a ``kill -9`` every standard reader reads everything up to the last closed chunk.
Files cut short otherwise (a power loss, another writer) are read by :func:`read_messages` up to their last
complete record, and :func:`recover` rewrites them.
"""

from __future__ import annotations

import copy
import functools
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


@dataclass
class TopicStats:
    type_name: str
    count: int = 0
    first_ns: int = 0
    last_ns: int = 0
    bytes: int = 0


ROSBAG2_VERSION = 9
"""The rosbag2 metadata version written (ROS 2 Jazzy's)."""


def rosbag2_metadata(files: list[tuple[str, dict[str, TopicStats]]], qos: dict[str, QosSpec],
                     ros_distro: str = "jazzy") -> dict:
    """The ``rosbag2_bagfile_information`` of a bag as rosbag2 (Jazzy, version 9) writes it: per topic name,
    type, ``cdr``, the offered QoS (a list, version 9), the RIHS01 type hash and the count; per file its path,
    start, duration and count."""

    def span(stats):
        firsts = [t.first_ns for t in stats.values() if t.count]
        lasts = [t.last_ns for t in stats.values() if t.count]
        start = min(firsts) if firsts else 0
        return start, (max(lasts) - start) if lasts else 0

    topics: dict[str, TopicStats] = {}
    for _, stats in files:
        for name, t in stats.items():
            cur = topics.get(name)
            if cur is None:
                topics[name] = TopicStats(t.type_name, t.count, t.first_ns, t.last_ns, t.bytes)
            else:
                cur.count += t.count
                cur.last_ns = max(cur.last_ns, t.last_ns)
                cur.first_ns = min(cur.first_ns, t.first_ns) if cur.first_ns else t.first_ns
    start, dur = span(topics)
    return {
        "version": ROSBAG2_VERSION,
        "storage_identifier": "mcap",
        "duration": {"nanoseconds": int(dur)},
        "starting_time": {"nanoseconds_since_epoch": int(start)},
        "message_count": int(sum(t.count for t in topics.values())),
        "topics_with_message_count": [
            {"topic_metadata": {"name": name, "type": t.type_name, "serialization_format": "cdr",
                                "offered_qos_profiles": copy.deepcopy(
                                    _qos_profiles((qos.get(name) or QosSpec()).to_yaml())),  # no YAML aliases
                                "type_description_hash": type_hash(t.type_name)},
             "message_count": int(t.count)}
            for name, t in topics.items()
        ],
        "compression_format": "",
        "compression_mode": "",
        "relative_file_paths": [f for f, _ in files],
        "files": [{"path": f, "starting_time": {"nanoseconds_since_epoch": int(span(st)[0])},
                   "duration": {"nanoseconds": int(span(st)[1])},
                   "message_count": int(sum(t.count for t in st.values()))} for f, st in files],
        "custom_data": {},
        "ros_distro": ros_distro,
    }


@functools.lru_cache(maxsize=256)
def _qos_profiles(text: str) -> list:
    import yaml

    return yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))


def dump_yaml(d: dict) -> str:
    """YAML as rosbag2 writes its metadata (block style, keys in order); libyaml's emitter where PyYAML has it
    (the recorder rewrites the metadata after every chunk)."""
    import yaml

    return yaml.dump(d, Dumper=getattr(yaml, "CSafeDumper", yaml.SafeDumper), sort_keys=False,
                     default_flow_style=False)


class BagWriter:
    """Write ROS 2 CDR messages as rosbag2 does with its MCAP storage.

    ``path`` ending in ``.mcap``: that one file. Otherwise a rosbag2 bag directory ``path/`` holding
    ``metadata.yaml`` and ``<name>_0.mcap`` (``ros2 bag record -o path -s mcap``'s layout). The MCAP carries
    a ``rosbag2`` metadata record whose ``serialized_metadata`` is the bag's metadata as rosbag2 serialises it
    (the YAML of ``rosbag2_bagfile_information``'s content, fields at its root).

    Crash tolerance: the open chunk is closed when it reaches ``chunk_size`` bytes or ``flush_interval_s``
    seconds after its first message; after each close the file is a complete MCAP (summary, footer) and
    ``metadata.yaml`` is rewritten after it (:mod:`~inf3dp_ros.ros_io.mcap_write`), so a SIGKILL loses only the
    open chunk. ``compression`` is ``"zstd"``, ``"lz4"`` or ``"none"``.
    """

    def __init__(self, path: str | Path, *, chunk_size: int = 256 * 1024,
                 compression: Literal["zstd", "lz4", "none"] = "zstd", flush_interval_s: float = 0.5):
        from .mcap_write import McapFileWriter

        if chunk_size <= 0 or not flush_interval_s > 0:
            raise InputError("chunk_size and flush_interval_s must be positive")
        if compression not in ("zstd", "lz4", "none"):
            raise InputError(f"unknown compression {compression!r} (zstd, lz4, none)")
        p = Path(path)
        if p.suffix == ".mcap":
            self.bag_dir: Path | None = None
            self.path = p
            p.parent.mkdir(parents=True, exist_ok=True)
        else:
            if p.exists() and (not p.is_dir() or any(p.iterdir())):
                raise InputError(f"{p} exists: a new bag needs a new or empty directory")
            p.mkdir(parents=True, exist_ok=True)
            self.bag_dir = p
            self.path = p / f"{p.name}_0.mcap"
        self._w = McapFileWriter(self.path, profile="ros2", library="inf3dp_ros recorder (rosbag2 mcap layout)",
                                 compression=compression)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._qos: dict[str, QosSpec] = {}
        self.stats: dict[str, TopicStats] = {}
        self._chunk_size = int(chunk_size)
        self._flush_interval = float(flush_interval_s)
        self._chunk_opened: float | None = None
        self._closed = False
        self.bytes_in = 0
        self._write_metadata()

    def add_topic(self, topic: str, type_name: str, qos: QosSpec | None = None) -> int:
        """Register a topic (idempotent); returns its channel id."""
        if topic in self._channels:
            return self._channels[topic]
        type_name = normalize_type(type_name)
        if type_name not in self._schemas:
            self._schemas[type_name] = self._w.add_schema(type_name, "ros2msg",
                                                          message_definition(type_name).encode())
        q = qos or QosSpec()
        meta = {"offered_qos_profiles": q.to_yaml()}
        h = type_hash(type_name)
        if h:
            meta["topic_type_hash"] = h
        cid = self._w.add_channel(topic, "cdr", self._schemas[type_name], meta)
        self._channels[topic] = cid
        self._qos[topic] = q
        self.stats[topic] = TopicStats(type_name)
        return cid

    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None) -> None:
        """Append one CDR-serialised message of a registered topic."""
        if self._closed:
            raise InputError(f"{self.path} is already closed")
        cid = self._channels[topic]
        st = self.stats[topic]
        self._w.add_message(cid, int(log_time_ns),
                            int(publish_time_ns if publish_time_ns is not None else log_time_ns), data,
                            sequence=st.count % 2**32)
        if st.count == 0:
            st.first_ns = int(log_time_ns)
        st.count += 1
        st.last_ns = int(log_time_ns)
        st.bytes += len(data)
        self.bytes_in += len(data)
        now = time.monotonic()
        if self._chunk_opened is None:
            self._chunk_opened = now
        if self._w.chunk_bytes >= self._chunk_size or now - self._chunk_opened >= self._flush_interval:
            self.flush()

    def metadata(self) -> dict:
        """The bag's ``rosbag2_bagfile_information`` (as of now)."""
        return rosbag2_metadata([(self.path.name, self.stats)], self._qos)

    def _write_metadata(self, flush=None) -> None:
        """The metadata record in the MCAP's tail, then ``metadata.yaml``: after ``flush`` (the MCAP's), so
        that the YAML never counts messages the file does not hold yet (a SIGKILL between the two leaves it
        one chunk behind)."""
        meta = self.metadata()
        self._w.set_metadata("rosbag2", {"serialized_metadata": dump_yaml(meta)})
        if flush is not None:
            flush()
        if self.bag_dir is not None:
            tmp = self.bag_dir / ".metadata.yaml.part"
            tmp.write_text(dump_yaml({"rosbag2_bagfile_information": meta}))
            tmp.replace(self.bag_dir / "metadata.yaml")

    def flush(self) -> None:
        """Close the open chunk: the file (and metadata.yaml) then hold everything written so far."""
        if self._closed:
            return
        self._write_metadata(self._w.flush)
        self._chunk_opened = None

    def maybe_flush(self) -> None:
        """Call periodically: closes the open chunk once it is ``flush_interval_s`` old."""
        if self._chunk_opened is not None and time.monotonic() - self._chunk_opened >= self._flush_interval:
            self.flush()

    def close(self) -> None:
        """Finalise (last chunk, metadata). Idempotent."""
        if self._closed:
            return
        try:
            self._write_metadata(self._w.close)
        finally:
            self._closed = True

    @property
    def closed(self) -> bool:
        return self._closed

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
    """True if ``path`` (a file, or every file of a bag directory) ends with an MCAP footer and magic."""
    p = Path(path)
    if p.is_dir():
        try:
            return all(is_finalised(f) for f in mcap_files(p))
        except InputError:
            return False
    try:
        with open(p, "rb") as f:
            f.seek(0, 2)
            if f.tell() < 8 + 37:
                return False
            f.seek(-8, 2)
            return f.read(8) == b"\x89MCAP0\r\n"
    except OSError:
        return False


MCAP_MAGIC = b"\x89MCAP0\r\n"


def mcap_files(path: str | Path) -> list[Path]:
    """The MCAP file(s) of a recording: ``path`` itself, or the files of a rosbag2 bag directory (from its
    ``metadata.yaml``, else its ``*.mcap``). InputError with what is wrong otherwise."""
    import yaml

    p = Path(path)
    if p.is_dir():
        meta = p / "metadata.yaml"
        files: list[Path] = []
        if meta.is_file():
            try:
                info = (yaml.safe_load(meta.read_text()) or {}).get("rosbag2_bagfile_information", {})
            except (yaml.YAMLError, AttributeError, OSError) as e:
                raise InputError(f"{meta} is not a rosbag2 metadata file ({e})") from None
            if info.get("storage_identifier", "mcap") != "mcap":
                raise InputError(f"{p} is a rosbag2 bag with {info.get('storage_identifier')!r} storage; only "
                                 f"MCAP bags are read (convert it with `ros2 bag convert`)")
            files = [p / f for f in info.get("relative_file_paths", []) or []]
            files = [f for f in files if f.is_file()]
        if not files:
            files = sorted(p.glob("*.mcap"))
        if not files:
            raise InputError(f"{p} is a directory but not a rosbag2 bag: no metadata.yaml listing MCAP files and "
                             f"no .mcap file in it")
        for f in files:
            _check_magic(f)
        return files
    if not p.exists():
        raise InputError(f"{p}: no such file or directory")
    if not p.is_file():
        raise InputError(f"{p} is not a regular file")
    _check_magic(p)
    return [p]


def _check_magic(p: Path) -> None:
    try:
        with open(p, "rb") as f:
            head = f.read(8)
    except OSError as e:
        raise InputError(f"cannot read {p}: {e.strerror}") from None
    if head != MCAP_MAGIC:
        what = "empty" if not head else "not an MCAP file (it does not start with the MCAP magic bytes)"
        raise InputError(f"{p} is {what}: give a recording (a rosbag2 bag directory or an .mcap file)")


def read_messages(path: str | Path, topics: list[str] | None = None,
                  _status: dict | None = None) -> Iterator[RawMessage]:
    """All complete messages of a recording (an MCAP file, or every MCAP file of a bag directory) in file
    order (also after a crash: stops at the first incomplete record). ``topics`` restricts the output to
    those topics."""
    status = _status if _status is not None else {}
    for f in mcap_files(path):
        yield from _read_file(f, topics, status)


def _read_file(p: Path, topics: list[str] | None, status: dict) -> Iterator[RawMessage]:
    from mcap.records import Channel, Chunk, Message, Schema
    from mcap.stream_reader import StreamReader

    want = set(topics) if topics else None
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    status.setdefault("truncated", False)
    status.setdefault("error", "")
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
    """Rewrite every complete message of ``src`` (a file or bag left by a crash, or cut short) into a new
    recording ``dst`` (a ``.mcap`` file, or a bag directory)."""
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise InputError("recover: the output must differ from the input")
    if dst.exists():
        raise InputError(f"recover: {dst} exists; give a new path")
    mcap_files(src)  # a clear error for what is not a recording
    if dst.suffix != ".mcap":
        _copy_messages(src, dst)
        return scan(dst)
    tmp = dst.with_name(f".{dst.name}.part")
    _copy_messages(src, tmp)
    tmp.replace(dst)
    return scan(dst)


def _copy_messages(src: Path, dst: Path) -> None:
    """Every complete message of ``src`` into a new recording at ``dst``, topics and QoS kept."""
    w = BagWriter(dst, flush_interval_s=3600.0, chunk_size=4 * 1024 * 1024)
    try:
        for m in read_messages(src):
            if m.topic not in w.stats:
                w.add_topic(m.topic, m.type_name, QosSpec.from_yaml(m.qos) if m.qos else None)
            w.write(m.topic, m.data, m.log_time_ns, m.publish_time_ns)
    finally:
        w.close()
