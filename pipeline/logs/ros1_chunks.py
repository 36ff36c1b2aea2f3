"""ROS 1 bags whose index is damaged or missing, read record by record from the start of the file.

Why not rosbags: its bag reader needs the index at the end of the file (the connection and
chunk-info records at the bag header's ``index_pos``, and the index-data records after every
chunk) before it yields any message; a bag cut short (a recorder killed, a copy broken off) or
with a damaged tail does not open at all ("Bag index looks damaged", "Bag is not indexed").

:class:`Ros1ChunksLog` walks the bag the way ``rosbag reindex`` does (format v2.0: the
``#ROSBAG V2.0`` line, the bag header record, then chunk records, op 5, holding connection
records, op 7, and message data records, op 2; index-data and chunk-info records, ops 4 and 6, are
skipped). It reads one chunk at a time, ``none`` / ``bz2`` / ``lz4`` as rosbags decompresses them,
up to the first record that does not parse; an uncompressed chunk the file ends in gives the
messages it holds in full (what a killed recorder leaves), a compressed one must be whole.
Connection records come from the readable part (rosbags' writer puts each once, in the chunk open
when it was added; rosbag's recorder repeats them in every chunk using them), so ``topics`` lists
what is readable. Messages are deserialised with the connections' message definitions, as
rosbags' ``AnyReader`` builds its typestore, and come in file order (chunk after chunk, records in
stored order: never re-sorted by receive time, as :class:`~fleetdata.pipeline.logs.rosbags_log.RosbagsLog`
gives an intact bag's). After the last readable one,
:class:`~fleetdata.pipeline.logs.errors.LogBroken` names the file and the byte offset where the damage
starts (for a bag that reads to its end, where its index should be).
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from rosbags.rosbag1 import Reader as Ros1Reader
from rosbags.rosbag1.reader import decompressors, normalize
from rosbags.typesys import Stores, TypesysError, get_types_from_msg, get_typestore
from rosbags.typesys.msg import normalize_msgtype
from rosbags.typesys.store import Typestore

from fleetdata.pipeline.logs.errors import READ_ERRORS, LogBroken, LogError
from fleetdata.pipeline.logs.messages import IMAGE_KIND, Record, ros_records
from fleetdata.pipeline.logs.reader import LogReader, message_records, nonempty

MAGIC = b"#ROSBAG V2.0\n"
OP_MESSAGE, OP_BAG_HEADER, OP_INDEX_DATA, OP_CHUNK, OP_CHUNK_INFO, OP_CONNECTION = 2, 3, 4, 5, 6, 7
# What damaged bytes raise while parsing or decompressing (lz4 raises RuntimeError).
_PARSE_ERRORS = READ_ERRORS + (RuntimeError, TypesysError)
_MESSAGE_ERRORS = READ_ERRORS + (AttributeError, TypeError)
_U32 = struct.Struct("<I")


def index_unusable(path: Path) -> bool:
    """rosbags' own bag reader refuses ``path`` (its header, index or chunk headers), as opposed to
    the message types in it: then reading record by record may recover the bag."""
    reader = Ros1Reader(path)
    try:
        reader.open()
    except READ_ERRORS:
        return True
    reader.close()
    return False


@dataclass(frozen=True)
class Damage:
    """Where the readable part of the bag ends and why."""

    offset: int
    why: str


@dataclass(frozen=True)
class _Connection:
    conn_id: int
    topic: str
    msgtype: str
    md5sum: str
    msgdef: str


@dataclass(frozen=True)
class _Message:
    group: int  # the chunk it is in (a record outside any chunk is a group of its own)
    conn_id: int
    recv_ns: int
    data: memoryview


class _Bad(Exception):
    """A record that does not parse, at ``offset`` in the file."""

    def __init__(self, offset: int, why: str):
        super().__init__(why)
        self.offset, self.why = offset, why


def _why(exc: BaseException) -> str:
    """An error as a cause: the checks here raise ValueError with a sentence; others say their type."""
    return str(exc) if type(exc) is ValueError else f"{type(exc).__name__}: {exc}"


def _fields(raw: bytes | memoryview) -> dict[str, bytes]:
    """A record header (``<len>name=value`` fields); ValueError when malformed."""
    fields, pos = {}, 0
    while pos < len(raw):
        (size,) = _U32.unpack_from(raw, pos)
        pos += 4
        if pos + size > len(raw):
            raise ValueError("a header field is longer than its header")
        name, sep, value = bytes(raw[pos : pos + size]).partition(b"=")
        if not sep:
            raise ValueError("a header field without '='")
        fields[name.decode()] = value
        pos += size
    return fields


def _op(fields: dict[str, bytes]) -> int:
    op = fields.get("op", b"")
    if len(op) != 1:
        raise ValueError("a record without an op field")
    return op[0]


def _uint32(fields: dict[str, bytes], name: str) -> int:
    return _U32.unpack(fields[name])[0]


def _time_ns(fields: dict[str, bytes]) -> int:
    sec, nsec = struct.unpack("<II", fields["time"])
    return sec * 1_000_000_000 + nsec


def _connection(fields: dict[str, bytes], data: bytes | memoryview) -> _Connection:
    info = _fields(data)
    return _Connection(
        _uint32(fields, "conn"),
        normalize(fields["topic"].decode()),
        normalize_msgtype(info["type"].decode()),
        info["md5sum"].decode(),
        info["message_definition"].decode(),
    )


def _records(buf: memoryview) -> Iterator[tuple[int, dict[str, bytes], memoryview]]:
    """``(offset, header fields, data)`` of each record in ``buf``; _Bad (offset in ``buf``) at one
    that is incomplete or does not parse."""
    pos = 0
    while pos < len(buf):
        try:
            if pos + 4 > len(buf):
                raise ValueError("the data ends inside a record")
            (head,) = _U32.unpack_from(buf, pos)
            if pos + 8 + head > len(buf):
                raise ValueError("the data ends inside a record header")
            fields = _fields(buf[pos + 4 : pos + 4 + head])
            (size,) = _U32.unpack_from(buf, pos + 4 + head)
            start = pos + 8 + head
            if start + size > len(buf):
                raise ValueError("the data ends inside a record")
        except _PARSE_ERRORS as exc:
            raise _Bad(pos, _why(exc)) from exc
        yield pos, fields, buf[start : start + size]
        pos = start + size


def _top_record(file: IO[bytes], size: int, pos: int) -> tuple[dict[str, bytes], int, int]:
    """The header fields of the top-level record at ``pos``, where its data starts, its length;
    _Bad when the header is not there whole or does not parse."""
    if pos + 8 > size:
        raise _Bad(pos, "the file ends inside a record header")
    file.seek(pos)
    (head,) = _U32.unpack(file.read(4))
    if pos + 8 + head > size:
        raise _Bad(pos, "the file ends inside a record header")
    raw = file.read(head + 4)
    try:
        fields = _fields(memoryview(raw)[:head])
    except _PARSE_ERRORS as exc:
        raise _Bad(pos, f"the record header does not parse ({_why(exc)})") from exc
    return fields, pos + 8 + head, _U32.unpack_from(raw, head)[0]


class _Walk:
    """The connection and message records of the bag in file order, then its Damage (if any)."""

    def __init__(self, file: IO[bytes], size: int, start: int):
        self._file, self._size, self._start = file, size, start
        self._group = 0

    def __iter__(self) -> Iterator[_Connection | _Message | Damage]:
        pos = self._start
        try:
            while pos < self._size:
                try:
                    fields, data_at, data_len = _top_record(self._file, self._size, pos)
                    op = _op(fields)
                    if op == OP_CHUNK:
                        yield from self._chunk(pos, fields, data_at, data_len)
                    else:
                        if data_at + data_len > self._size:
                            raise ValueError("the file ends inside the record")
                        if op in (OP_CONNECTION, OP_MESSAGE):
                            self._group += 1
                            yield from self._item(op, fields, memoryview(self._read(data_at, data_len)))
                        elif op not in (OP_INDEX_DATA, OP_CHUNK_INFO):
                            raise ValueError(f"a record of unknown op {op}")
                except _Bad:
                    raise
                except _PARSE_ERRORS as exc:
                    raise _Bad(pos, _why(exc)) from exc
                pos = data_at + data_len
        except _Bad as bad:
            yield Damage(bad.offset, bad.why)

    def _read(self, at: int, n: int) -> bytes:
        self._file.seek(at)
        return self._file.read(n)

    def _chunk(
        self, pos: int, fields: dict[str, bytes], data_at: int, data_len: int
    ) -> Iterator[_Connection | _Message]:
        """The records of one chunk; _Bad at the first one that is not there whole."""
        compression = fields["compression"].decode()
        if compression not in decompressors:
            raise ValueError(f"chunk compression {compression!r} is not supported")
        self._group += 1
        available = min(data_len, self._size - data_at)
        if compression == "none":  # records are at their own file offsets: keep every whole one
            buf = memoryview(self._read(data_at, available))
            base = data_at
        else:
            if available < data_len:
                raise ValueError(f"the file ends inside the {compression} chunk")
            try:
                buf = memoryview(decompressors[compression](self._read(data_at, data_len)))
            except _PARSE_ERRORS as exc:
                raise ValueError(f"the {compression} chunk does not decompress ({_why(exc)})") from exc
            base = None
        try:
            for offset, rec_fields, data in _records(buf):
                try:
                    yield from self._item(_op(rec_fields), rec_fields, data)
                except _PARSE_ERRORS as exc:
                    raise _Bad(offset, _why(exc)) from exc
        except _Bad as bad:
            if base is None:
                raise _Bad(pos, f"a record inside the {compression} chunk: {bad.why}") from bad
            raise _Bad(base + bad.offset, bad.why) from bad
        if available < data_len:
            raise _Bad(data_at + available, "the file ends inside the chunk")

    def _item(self, op: int, fields: dict[str, bytes], data: memoryview) -> Iterator[_Connection | _Message]:
        if op == OP_CONNECTION:
            yield _connection(fields, data)
        elif op == OP_MESSAGE:
            yield _Message(self._group, _uint32(fields, "conn"), _time_ns(fields), data)
        else:
            raise ValueError(f"a record of op {op} where a connection or message belongs")


def _in_order(walk: Iterator[_Connection | _Message | Damage], wanted: set[int]) -> Iterator[_Message | Damage]:
    """The messages of the connections ``wanted`` in file order; then the Damage."""
    for item in walk:
        if isinstance(item, _Message) and item.conn_id in wanted:
            yield item
        elif isinstance(item, Damage):
            yield item
            return


class Ros1ChunksLog(LogReader):
    """A ROS 1 bag rosbags refuses (``refused``: its LogError), read from the start (module
    docstring). Opening scans the readable part once for its connections; raises LogError
    (``refused`` with why) when the file is not a v2.0 bag or nothing in it is readable."""

    def __init__(self, path: Path, source: str, refused: LogError):
        self.path, self.source = Path(path), source
        self._refused = refused.detail
        self._file: IO[bytes] | None = None
        try:
            self._file = self.path.open("rb")
            self._size = self.path.stat().st_size
            self._start, index_pos = self._bag_header()
            connections: dict[int, _Connection] = {}
            end = Damage(index_pos if 0 < index_pos <= self._size else self._size, "the bag has no usable index")
            for item in _Walk(self._file, self._size, self._start):
                if isinstance(item, _Connection):
                    connections.setdefault(item.conn_id, item)
                elif isinstance(item, Damage):
                    end = item
            if not connections:
                raise ValueError(f"no connection record is readable before byte {end.offset} ({end.why})")
            self._store = self._typestore(connections.values())
        except (*_PARSE_ERRORS, _Bad) as exc:
            self.close()
            why = exc.why if isinstance(exc, _Bad) else _why(exc)
            raise LogError(refused.reason, f"{refused.detail}; read from the start: {why}") from exc
        self._connections = dict(sorted(connections.items()))
        self._end = end
        self.topics = {c.topic: c.msgtype for c in self._connections.values()}

    def _bag_header(self) -> tuple[int, int]:
        """(offset after the bag header record, its index_pos); ValueError when not a v2.0 bag."""
        file = self._file
        assert file is not None  # called by __init__ once the file is open
        file.seek(0)
        if file.read(len(MAGIC)) != MAGIC:
            raise ValueError("the file does not start with '#ROSBAG V2.0'")
        fields, data_at, data_len = _top_record(file, self._size, len(MAGIC))
        if _op(fields) != OP_BAG_HEADER:
            raise ValueError("the first record is not the bag header")
        if fields.get("encryptor"):
            raise ValueError(f"bag encryption {fields['encryptor'].decode()!r} is not supported")
        return data_at + data_len, struct.unpack("<Q", fields["index_pos"])[0]

    @staticmethod
    def _typestore(connections: Iterable[_Connection]) -> Typestore:
        """A typestore from the connections' message definitions, checked against their md5sums
        (what AnyReader does at opening)."""
        types: dict = {}
        for c in connections:
            types.update(get_types_from_msg(c.msgdef, c.msgtype))
        store = get_typestore(Stores.EMPTY)
        store.register(types)
        for c in connections:
            if c.md5sum and (have := store.generate_msgdef(c.msgtype)[1]) != c.md5sum:
                raise ValueError(f"message type {c.msgtype!r} hash mismatch {have} != {c.md5sum}")
        return store

    def read(
        self,
        roles: Mapping[str, str],
        want_image: Callable[[int], bool] | None = None,
        tf_frames: tuple[str, str] | None = None,
    ) -> Iterator[tuple[str, Record]]:
        assert self._file is not None, "read() after close()"
        role_of = {topic: role for role, topic in roles.items()}
        wanted = [cid for cid, c in self._connections.items() if c.topic in role_of]
        counts = dict.fromkeys(role_of, 0)
        messages = _in_order(iter(_Walk(self._file, self._size, self._start)), set(wanted))
        last_recv = None
        end = self._end
        for item in messages:  # the walk turns every failure, I/O included, into its Damage
            if isinstance(item, Damage):
                end = item
                break
            last_recv = item.recv_ns
            conn = self._connections[item.conn_id]
            role, index = role_of[conn.topic], counts[conn.topic]
            counts[conn.topic] += 1
            yield from message_records(
                role,
                conn.topic,
                IMAGE_KIND.get(conn.msgtype, "raw"),
                index,
                item.recv_ns,
                lambda: ros_records(
                    role,
                    conn.msgtype,
                    self._store.deserialize_ros1(bytes(nonempty(item.data)), conn.msgtype),
                    item.recv_ns,
                    index,
                    tf_frames,
                ),
                _MESSAGE_ERRORS,
                want_image,
            )
        where = "before the first message" if last_recv is None else f"after receive time {last_recv}"
        raise LogBroken(
            f"{self.source}: the log cannot be read {where}: {self.path.name} is damaged from byte "
            f"{end.offset} ({end.why}); read chunk by chunk up to there, as rosbags cannot open it "
            f"({self._refused})",
            last_recv,
        )

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
