"""MCAP files read record by record in file order, where a damaged chunk costs only itself.

:class:`McapFile` opens one ``.mcap`` file and lists its channels and schemas; :meth:`McapFile.items`
yields ``(channel, message)`` for the wanted channels in FILE order (chunk after chunk, records in
the order they are stored inside a chunk: never re-sorted by log time), and a :class:`Lost` for
each stretch that does not read, then goes on at the next good chunk.

Where the channels and chunks come from:

- **summary**: when the footer points at a summary section that parses in full (bounded by the
  file: no record may claim more bytes than the section holds), lists the channels and whose chunk
  indexes all point at chunk records inside the data section. Chunks are read in offset order,
  those holding none of the wanted channels skipped.
- **scan**: otherwise (a killed recorder leaves no footer; a summary garbled or pointed at
  garbage), one pass over the records from the start, up to the data-end record. A file that ends
  without its footer, or whose summary is unusable, has that noted in :attr:`McapFile.damage` (a
  valid file written without a summary, footer ``summary_start`` 0, is not damage).

A chunk is all or nothing: its records are decompressed (declared size bounded by
:data:`MAX_CHUNK_BYTES`), CRC-checked (where the writer filled the CRC in) and parsed in full
before any is yielded; one that fails is a :class:`Lost` (byte offset, time span from its header,
messages per channel from the message-index records that follow it, when they read). Reading
resumes at the record after it when its length is plausible (it ends inside the file, and a
record starts there); else at the next byte that starts a plausible chunk header.

Why our own top-level loop: mcap's readers stop at the first damaged record (``StreamReader``
raises and leaves the stream at an unknown position, ``NonSeekingReader`` raises at the first bad
CRC, ``SeekingReader.get_summary`` follows a garbled length into a ``MemoryError``); none resyncs.
The records themselves are parsed by mcap's own classes (``mcap.records``), the summary section by
mcap's summary reader over the bounded section bytes.
"""

from __future__ import annotations

import io
import mmap
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.reader import _read_summary_from_stream_reader
from mcap.records import Channel, Message, MessageIndex, Schema
from mcap.stream_reader import StreamReader
from mcap.summary import Summary

from fleetdata.pipeline.logs.errors import READ_ERRORS, LogDamage

MAGIC = b"\x89MCAP0\r\n"
FOOTER_LEN = 1 + 8 + 20  # opcode, length, summary_start, summary_offset_start, summary_crc
# A chunk's declared uncompressed size is allocated before it is checked: bound it (writers use
# 1-64 MiB chunks; rosbag2's default is 4 MiB).
MAX_CHUNK_BYTES = 1 << 28
COMPRESSIONS = ("", "zstd", "lz4")
_CHUNK_HEAD = struct.Struct("<QQQI")  # message start, end, uncompressed size, uncompressed crc
_CHUNK_FIXED = _CHUNK_HEAD.size + 4 + 8  # + compression string length + records length
_OP_LEN = struct.Struct("<BQ")
# What damaged bytes raise in mcap's record classes and the decompressors (lz4: RuntimeError).
DAMAGE_ERRORS = READ_ERRORS + (McapError, zstandard.ZstdError, RuntimeError)


@dataclass(frozen=True)
class Lost:
    """Bytes ``offset`` .. ``end`` of the file that did not read (``why``). ``first_ns`` /
    ``last_ns``: the log-time span of the chunk's messages when its header read; ``counts``:
    messages lost per channel id, from its message indexes (empty when unknown)."""

    offset: int
    end: int
    why: str
    first_ns: int | None = None
    last_ns: int | None = None
    counts: dict[int, int] = field(default_factory=dict)


@dataclass(frozen=True)
class _ChunkHead:
    start_ns: int
    end_ns: int
    size: int
    crc: int
    compression: str
    data_at: int  # file offset of the compressed records
    data_len: int


def _chunk_head(mm: mmap.mmap | bytes, pos: int, length: int) -> _ChunkHead:
    """The header of the chunk record at ``pos`` (body ``length`` bytes); ValueError unless it is
    self-consistent (the plausibility test resyncing relies on)."""
    body = pos + 9
    if length < _CHUNK_FIXED:
        raise ValueError(f"a chunk record of {length} bytes is shorter than a chunk header")
    start, end, size, crc = _CHUNK_HEAD.unpack_from(mm, body)
    (n,) = struct.unpack_from("<I", mm, body + _CHUNK_HEAD.size)
    if n > 8:
        raise ValueError(f"a chunk compression name of {n} bytes")
    compression = bytes(mm[body + _CHUNK_HEAD.size + 4 : body + _CHUNK_HEAD.size + 4 + n]).decode("ascii")
    (data_len,) = struct.unpack_from("<Q", mm, body + _CHUNK_HEAD.size + 4 + n)
    data_at = body + _CHUNK_FIXED + n
    if compression not in COMPRESSIONS:
        raise ValueError(f"chunk compression {compression!r} is not supported")
    if data_at + data_len != body + length:
        raise ValueError(f"the chunk's records ({data_len} bytes) do not fill its record ({length} bytes)")
    if start > end:
        raise ValueError(f"the chunk's message times run backwards ({start} > {end})")
    if size > MAX_CHUNK_BYTES:
        raise ValueError(f"the chunk declares {size} uncompressed bytes (more than {MAX_CHUNK_BYTES})")
    return _ChunkHead(start, end, size, crc, compression, data_at, data_len)


def _decompressed(mm: mmap.mmap, head: _ChunkHead) -> bytes:
    data = mm[head.data_at : head.data_at + head.data_len]
    if head.compression == "zstd":
        out = zstandard.ZstdDecompressor().decompress(data, max_output_size=head.size)
    elif head.compression == "lz4":
        out = lz4.frame.decompress(data)
    else:
        out = bytes(data)
    if len(out) != head.size:
        raise ValueError(f"the chunk decompresses to {len(out)} bytes, its header says {head.size}")
    if head.crc and zlib.crc32(out) != head.crc:
        raise ValueError(f"the chunk fails its checksum (CRC32 {zlib.crc32(out):#010x} != {head.crc:#010x})")
    return out


def _chunk_records(buf: bytes) -> list[Schema | Channel | Message]:
    """Every schema, channel and message record of a decompressed chunk, in stored order;
    ValueError at a record that runs past the chunk."""
    out: list[Schema | Channel | Message] = []
    pos = 0
    while pos < len(buf):
        if pos + 9 > len(buf):
            raise ValueError("the chunk ends inside a record header")
        op, length = _OP_LEN.unpack_from(buf, pos)
        if pos + 9 + length > len(buf):
            raise ValueError(f"a record of {length} bytes runs past the end of its chunk")
        stream = ReadDataStream(io.BytesIO(buf[pos + 9 : pos + 9 + length]))
        if op == Opcode.MESSAGE:
            out.append(Message.read(stream, length))
        elif op == Opcode.CHANNEL:
            out.append(Channel.read(stream))
        elif op == Opcode.SCHEMA:
            out.append(Schema.read(stream))
        pos += 9 + length
    return out


class McapFile:
    """One MCAP file opened for :meth:`items` (module docstring). Raises ValueError / McapError
    when it is not MCAP (bad magic) or its header record does not read."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._file = self.path.open("rb")
        try:
            self.size = self.path.stat().st_size
            if self.size < len(MAGIC) + 9 or self._file.read(len(MAGIC)) != MAGIC:
                raise ValueError(f"{self.path.name} does not start with the MCAP magic")
            self._mm = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)
            op, length = _OP_LEN.unpack_from(self._mm, len(MAGIC))
            if op != Opcode.HEADER or len(MAGIC) + 9 + length > self.size:
                raise ValueError(f"{self.path.name} has no MCAP header record")
            self._data_start = len(MAGIC) + 9 + length
            self.damage: list[str] = []  # what is wrong with the file as a whole (not one chunk)
            self.no_footer = False  # it ends without its footer: said unless its last record is cut too
            self.summary = self._summary()
        except BaseException:
            self.close()
            raise
        self.channels: dict[int, Channel] = {}
        self.schemas: dict[int, Schema] = {}
        if self.summary is not None:
            self.channels, self.schemas = dict(self.summary.channels), dict(self.summary.schemas)
        else:
            self._scan_listing()

    # -- the summary --------------------------------------------------------------------------
    def _summary(self) -> Summary | None:
        """The summary when usable (module docstring); else None, with the reason in ``damage``."""
        mm, size = self._mm, self.size
        footer_at = size - len(MAGIC) - FOOTER_LEN
        if mm[size - len(MAGIC) :] != MAGIC or footer_at < self._data_start or mm[footer_at] != Opcode.FOOTER:
            self.no_footer = True
            return None
        summary_start, _, _ = struct.unpack_from("<QQI", mm, footer_at + 9)
        if summary_start == 0:
            return None  # written without a summary: nothing is wrong
        if not self._data_start <= summary_start < footer_at:
            self.damage.append(f"its footer points the summary at byte {summary_start}, outside the file's records")
            return None
        section = mm[summary_start:size]  # through the footer, where mcap's summary reader stops
        try:
            reader = StreamReader(io.BytesIO(section), skip_magic=True, record_size_limit=len(section))
            summary = _read_summary_from_stream_reader(reader)
            self._check(summary, summary_start)
        except DAMAGE_ERRORS as exc:
            self.damage.append(f"its summary does not read ({type(exc).__name__}: {exc})")
            return None
        if summary is None or not summary.channels:
            self.damage.append("its summary lists no channels")
            return None
        return summary

    def _check(self, summary: Summary | None, summary_start: int) -> None:
        """ValueError unless every chunk index points at a whole chunk record before the summary."""
        for index in summary.chunk_indexes if summary else ():
            at, n = index.chunk_start_offset, index.chunk_length
            if not (self._data_start <= at and at + n <= summary_start and self._mm[at] == Opcode.CHUNK):
                raise ValueError(f"a chunk index points at byte {at}, where no chunk record is")
            if _OP_LEN.unpack_from(self._mm, at)[1] + 9 != n:
                raise ValueError(f"the chunk at byte {at} is not the length its index says")

    # -- the scan -----------------------------------------------------------------------------
    def _scan_listing(self) -> None:
        """Channels and schemas from every readable record (a full pass: files without a summary)."""
        for item in self._scan(None, listing=True):
            if isinstance(item, Channel):
                self.channels.setdefault(item.id, item)
            elif isinstance(item, Schema):
                self.schemas.setdefault(item.id, item)

    def _plausible_record(self, pos: int) -> bool:
        """A record (or the end of the file) starts at ``pos``: a known opcode whose length fits."""
        if pos == self.size:
            return True
        if pos + 9 > self.size:
            return False
        op, length = _OP_LEN.unpack_from(self._mm, pos)
        return 1 <= op <= 0x0F and pos + 9 + length <= self.size

    def _next_chunk(self, after: int) -> int:
        """The offset of the next plausible chunk record after ``after``, or the file size."""
        pos = after
        while (pos := self._mm.find(b"\x06", pos + 1)) >= 0 and pos + 9 + _CHUNK_FIXED <= self.size:
            length = _OP_LEN.unpack_from(self._mm, pos)[1]
            if pos + 9 + length <= self.size and self._plausible_record(pos + 9 + length):
                try:
                    _chunk_head(self._mm, pos, length)
                except DAMAGE_ERRORS:
                    continue
                return pos
        return self.size

    def _counts(self, pos: int) -> dict[int, int]:
        """Messages per channel of the message-index records starting at ``pos`` (they follow a chunk)."""
        counts: dict[int, int] = {}
        while pos + 9 <= self.size and self._mm[pos] == Opcode.MESSAGE_INDEX:
            length = _OP_LEN.unpack_from(self._mm, pos)[1]
            if pos + 9 + length > self.size:
                break
            try:
                index = MessageIndex.read(ReadDataStream(io.BytesIO(self._mm[pos + 9 : pos + 9 + length])))
            except DAMAGE_ERRORS:
                break
            counts[index.channel_id] = counts.get(index.channel_id, 0) + len(index.records)
            pos += 9 + length
        return counts

    def _chunk(self, pos: int, length: int) -> tuple[list[Schema | Channel | Message] | Lost, int]:
        """(the records of the chunk at ``pos``, or its Lost; where reading goes on)."""
        head = None
        try:
            if pos + 9 > self.size:
                raise ValueError("the file ends inside a chunk record's header")
            if pos + 9 + length > self.size:
                raise ValueError(f"the chunk record claims {length + 9} bytes, the file has {self.size - pos} from it")
            head = _chunk_head(self._mm, pos, length)
            return _chunk_records(_decompressed(self._mm, head)), pos + 9 + length
        except DAMAGE_ERRORS as exc:
            why = str(exc) if type(exc) is ValueError else f"{type(exc).__name__}: {exc}"
            boundary = pos + 9 + length
            if boundary <= self.size and self._plausible_record(boundary):
                resume, counts = boundary, self._counts(boundary)
            else:
                resume, counts = self._next_chunk(pos), {}
            first, last = (head.start_ns, head.end_ns) if head else (None, None)
            return Lost(pos, resume, why, first, last, counts), resume

    def _scan(self, channel_ids: set[int] | None, listing: bool = False) -> Iterator:
        """Records from the start of the data section (module docstring): schemas and channels too
        when ``listing``; messages of ``channel_ids``; a Lost per stretch that does not read."""
        mm, pos = self._mm, self._data_start
        while pos < self.size:
            if mm[pos] != Opcode.CHUNK and not self._plausible_record(pos):
                resume = self._next_chunk(pos)
                why = "the file ends inside a record" if resume == self.size else "no record starts here"
                yield Lost(pos, resume, why)
                pos = resume
                continue
            op, length = _OP_LEN.unpack_from(mm, pos)
            if op in (Opcode.DATA_END, Opcode.FOOTER):
                return
            if op == Opcode.CHUNK:
                records, pos = self._chunk(pos, length)
                if isinstance(records, Lost):
                    yield records
                    continue
                yield from self._wanted(records, channel_ids, listing)
                continue
            if op in (Opcode.MESSAGE, Opcode.CHANNEL, Opcode.SCHEMA):
                try:
                    yield from self._wanted(_chunk_records(bytes(mm[pos : pos + 9 + length])), channel_ids, listing)
                except DAMAGE_ERRORS as exc:
                    yield Lost(pos, pos + 9 + length, f"a record does not parse ({type(exc).__name__}: {exc})")
            pos += 9 + length

    def _wanted(self, records, channel_ids: set[int] | None, listing: bool) -> Iterator:
        for record in records:
            if isinstance(record, Message):
                if channel_ids is not None and record.channel_id in channel_ids:
                    yield record
            elif listing:
                yield record

    def items(self, channel_ids: set[int]) -> Iterator[Message | Lost]:
        """The messages of ``channel_ids`` in file order, and a Lost per stretch that does not read."""
        if self.summary is None or not self.summary.chunk_indexes:
            yield from self._scan(channel_ids)
            return
        for index in sorted(self.summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            if index.message_index_offsets and not channel_ids & index.message_index_offsets.keys():
                continue
            records, _ = self._chunk(index.chunk_start_offset, index.chunk_length - 9)
            if isinstance(records, Lost):
                yield Lost(
                    records.offset,
                    index.chunk_start_offset + index.chunk_length,
                    records.why,
                    index.message_start_time,
                    index.message_end_time,
                    records.counts,
                )
                continue
            yield from self._wanted(records, channel_ids, False)

    def close(self) -> None:
        """Idempotent: closing a closed mmap or file does nothing."""
        if hasattr(self, "_mm"):  # not made when opening failed before the magic check
            self._mm.close()
        self._file.close()


def file_damage(source: str, mcap: McapFile, cut: bool) -> list[LogDamage]:
    """One problem per thing wrong with the file as a whole (read by scanning instead); ``cut``: a
    Lost reached the end of the file (whose own problem says it is cut short)."""
    whys = [*mcap.damage]
    if mcap.no_footer and not cut:
        whys.append("the file ends without its summary and footer (its recorder was killed, or the copy cut)")
    return [
        LogDamage("unreadable", f"{source}: {mcap.path.name}: {why}; read by scanning its records from the start")
        for why in whys
    ]


def lost_damage(source: str, mcap: McapFile, lost: Lost, channel_ids: set[int]) -> LogDamage:
    """The problem of one stretch of ``mcap`` that did not read, counting the messages of
    ``channel_ids`` (the topics being read) it held where its message indexes say."""
    held = {
        mcap.channels[cid].topic if cid in mcap.channels else f"channel {cid}": n
        for cid, n in sorted(lost.counts.items())
        if cid in channel_ids and n
    }
    if held:
        what = "lost " + ", ".join(f"{n} message(s) of {topic}" for topic, n in held.items())
    elif lost.counts:
        what = "it held none of the topics read"
    else:
        what = "lost the messages in it (how many is not known)"
    span = f", log times {lost.first_ns}..{lost.last_ns}" if lost.first_ns is not None else ""
    resume = f"read on from byte {lost.end}" if lost.end < mcap.size else "the file ends there"
    return LogDamage(
        "unreadable",
        f"{source}: {mcap.path.name} bytes {lost.offset}..{lost.end} do not read ({lost.why}{span}): {what}; {resume}",
        lost.first_ns,
        lost.last_ns,
    )
