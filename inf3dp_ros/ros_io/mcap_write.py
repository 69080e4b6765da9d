"""An MCAP writer whose file is a complete, valid MCAP after every closed chunk (so a SIGKILL loses only the
open chunk, and the standard readers, seeking or streaming, read the rest).

Built on the ``mcap`` package's public record types (``mcap.records``) and record serialiser
(``mcap.data_stream.RecordBuilder``), following the MCAP specification: header; then chunks, each followed by
its message indexes; then the *tail*: the metadata records, the data end, the summary (schemas, channels,
statistics, chunk indexes, metadata indexes), the summary offsets, the footer and the closing magic.

Each :meth:`McapFileWriter.flush` writes the new chunk, its message indexes and a fresh tail with **one**
``pwrite`` at the offset where the previous tail began: the bytes before that offset never change, and a
process killed at any moment leaves either the previous complete file or the new one (a write to a regular
file is not torn by a signal). Only a power loss can leave a torn tail; ``inf3dp recover`` then rewrites the
complete chunks (:func:`~inf3dp_ros.ros_io.mcap_io.recover`).
"""

from __future__ import annotations

import os
import zlib
from pathlib import Path

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    Message,
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

MAGIC = b"\x89MCAP0\r\n"


def _compressor(name: str):
    if name == "zstd":
        import zstandard

        c = zstandard.ZstdCompressor()
        return c.compress
    if name == "lz4":
        import lz4.frame

        return lz4.frame.compress
    if name in ("", "none"):
        return None
    raise ValueError(f"unknown compression {name!r} (zstd, lz4, none)")


class McapFileWriter:
    """Chunked MCAP file; see the module docstring. ``compression``: ``zstd``, ``lz4`` or ``none``."""

    def __init__(self, path: str | Path, profile: str = "ros2", library: str = "inf3dp_ros",
                 compression: str = "zstd"):
        self.path = Path(path)
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_TRUNC, 0o644)
        self._compress = _compressor(compression)
        self._compression = "" if self._compress is None else compression
        b = RecordBuilder()
        Header(profile=profile, library=library).write(b)
        head = MAGIC + b.end()
        self._data_end = len(head)  # where the tail begins
        self._file_end = 0
        self._pwrite(head, 0)
        self._file_end = self._data_end
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._chunk = RecordBuilder()
        self._chunk_n = 0
        self._chunk_t0 = self._chunk_t1 = 0
        self._indexes: dict[int, MessageIndex] = {}
        self._new_records: list = []  # schemas/channels registered since the last chunk
        self.message_count = 0
        self.channel_counts: dict[int, int] = {}
        self.t_start = self.t_end = 0
        self.metadata: dict[str, dict[str, str]] = {}
        self.closed = False

    # -- registration ---------------------------------------------------------------------------
    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self.schemas) + 1
        s = Schema(id=sid, data=bytes(data), encoding=encoding, name=name)
        self.schemas[sid] = s
        self._new_records.append(s)
        return sid

    def add_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]) -> int:
        cid = len(self.channels) + 1
        c = Channel(id=cid, topic=topic, message_encoding=message_encoding, metadata=dict(metadata),
                    schema_id=schema_id)
        self.channels[cid] = c
        self.channel_counts[cid] = 0
        self._new_records.append(c)
        return cid

    def set_metadata(self, name: str, values: dict[str, str]) -> None:
        """A metadata record (written in every tail; the latest values win)."""
        self.metadata[name] = dict(values)

    # -- messages ----------------------------------------------------------------------------------
    def add_message(self, channel_id: int, log_time: int, publish_time: int, data: bytes, sequence: int = 0) -> None:
        if self._new_records:  # schemas and channels go into the chunk before their first message
            for r in self._new_records:
                r.write(self._chunk)
            self._new_records = []
        if self._chunk_n == 0:
            self._chunk_t0 = self._chunk_t1 = log_time
        idx = self._indexes.get(channel_id)
        if idx is None:
            idx = self._indexes[channel_id] = MessageIndex(channel_id=channel_id, records=[])
        idx.records.append((log_time, self._chunk.count))
        Message(channel_id=channel_id, log_time=log_time, data=bytes(data), publish_time=publish_time,
                sequence=sequence).write(self._chunk)
        self._chunk_n += 1
        self._chunk_t0 = min(self._chunk_t0, log_time)
        self._chunk_t1 = max(self._chunk_t1, log_time)
        if self.message_count == 0:
            self.t_start = log_time
        self.t_start, self.t_end = min(self.t_start, log_time), max(self.t_end, log_time)
        self.message_count += 1
        self.channel_counts[channel_id] = self.channel_counts.get(channel_id, 0) + 1

    @property
    def chunk_bytes(self) -> int:
        """Uncompressed bytes in the open chunk."""
        return self._chunk.count

    def flush(self) -> None:
        """Close the open chunk (if any) and rewrite the tail: the file on disk is then a complete MCAP."""
        if self.closed:
            return
        body = b""
        if self._chunk_n:
            raw = self._chunk.end()
            data = self._compress(raw) if self._compress else raw
            b = RecordBuilder()
            Chunk(compression=self._compression, data=data, message_end_time=self._chunk_t1,
                  message_start_time=self._chunk_t0, uncompressed_crc=zlib.crc32(raw),
                  uncompressed_size=len(raw)).write(b)
            chunk_rec = b.end()
            chunk_start = self._data_end
            offsets = {}
            ib = RecordBuilder()
            for cid, idx in self._indexes.items():
                offsets[cid] = chunk_start + len(chunk_rec) + ib.count
                idx.write(ib)
            index_rec = ib.end()
            self._chunk_indexes.append(ChunkIndex(
                chunk_length=len(chunk_rec), chunk_start_offset=chunk_start, compression=self._compression,
                compressed_size=len(data), message_end_time=self._chunk_t1, message_index_length=len(index_rec),
                message_index_offsets=offsets, message_start_time=self._chunk_t0, uncompressed_size=len(raw)))
            body = chunk_rec + index_rec
            self._chunk = RecordBuilder()
            self._chunk_n = 0
            self._indexes = {}
        tail = self._tail(self._data_end + len(body))
        self._pwrite(body + tail, self._data_end)
        self._data_end += len(body)

    def close(self) -> None:
        if self.closed:
            return
        self.flush()
        self.closed = True
        os.close(self._fd)

    # -- internals ----------------------------------------------------------------------------------
    def _pwrite(self, data: bytes, offset: int) -> None:
        mv = memoryview(data)
        n = 0
        while n < len(mv):
            n += os.pwrite(self._fd, mv[n:], offset + n)
        end = offset + len(data)
        if end < self._file_end:
            os.ftruncate(self._fd, end)
        self._file_end = end

    def _tail(self, at: int) -> bytes:
        """Metadata, data end, summary, summary offsets, footer and magic for a tail starting at offset ``at``."""
        b = RecordBuilder()
        meta_idx = []
        for name, values in self.metadata.items():
            start = b.count
            Metadata(name=name, metadata=values).write(b)
            meta_idx.append(MetadataIndex(offset=at + start, length=b.count - start, name=name))
        DataEnd(data_section_crc=0).write(b)
        summary_start = at + b.count
        groups = []

        def group(opcode, records):
            if not records:
                return
            s = b.count
            for r in records:
                r.write(b)
            groups.append(SummaryOffset(group_opcode=opcode, group_start=at + s, group_length=b.count - s))

        group(Opcode.SCHEMA, list(self.schemas.values()))
        group(Opcode.CHANNEL, list(self.channels.values()))
        group(Opcode.STATISTICS, [Statistics(
            attachment_count=0, channel_count=len(self.channels), channel_message_counts=dict(self.channel_counts),
            chunk_count=len(self._chunk_indexes), message_count=self.message_count,
            message_end_time=self.t_end, message_start_time=self.t_start, metadata_count=len(self.metadata),
            schema_count=len(self.schemas))])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.METADATA_INDEX, meta_idx)
        offsets_start = at + b.count
        for g in groups:
            g.write(b)
        Footer(summary_start=summary_start, summary_offset_start=offsets_start, summary_crc=0).write(b)
        return b.end() + MAGIC
