"""What every container reader offers: topics, and one streaming pass over chosen topics.

A reader is a context manager. ``topics`` maps topic -> message type (ROS 2 spelling).
:meth:`LogReader.read` yields ``(role, record)`` in file order (records from
:mod:`fleetdata.pipeline.logs.messages`); a message that does not deserialise is a ``BadMsg`` and reading
goes on; a part of the container that does not read but is read past (a corrupt MCAP chunk) is
one :class:`~fleetdata.pipeline.logs.errors.LogDamage` in :meth:`LogReader.damage` after the read;
if the container itself breaks off part-way, everything before is yielded and then
:class:`~fleetdata.pipeline.logs.errors.LogBroken` is raised. Opening raises
:class:`~fleetdata.pipeline.logs.errors.LogError` (``unreadable``) naming the file.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Mapping, Sequence
from pathlib import Path
from typing import TypeVar

from fleetdata.pipeline.logs.errors import LogDamage
from fleetdata.pipeline.logs.messages import BadMsg, ImageMsg, Record

_Data = TypeVar("_Data", bytes, memoryview)


class LogReader(ABC):
    path: Path
    source: str  # the log's identity in problem texts
    topics: dict[str, str]

    @abstractmethod
    def read(
        self,
        roles: Mapping[str, str],
        want_image: Callable[[int], bool] | None = None,
        tf_frames: tuple[str, str] | None = None,
    ) -> Iterator[tuple[str, Record]]:
        """Stream the topics ``roles`` (role -> topic). ``want_image(index)`` False: that still
        image is counted but not deserialised (video packets are always read: frames reference
        each other). ``tf_frames``: the (parent, child) pair a tf odometry topic is read for."""

    def damage(self) -> list[LogDamage]:
        """What the last :meth:`read` read past (and what opening found), one problem row each;
        empty for readers that have no way to read past damage."""
        return []

    def release_calibration(self) -> dict | None:
        """The camera the log's release carries, as a document of the fleetdata calibration JSON
        schema (``{"camera": CameraModel.to_dict(), "mount": CameraMount.to_dict() or absent}``),
        or None: ROS containers carry none (their calibration is a file named by the build spec)."""
        return None

    def close(self) -> None:
        """Release the container (idempotent)."""

    def __enter__(self) -> LogReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def message_records(
    role: str,
    topic: str,
    kind: str,
    index: int,
    recv_ns: int,
    decode: Callable[[], Sequence[Record]],
    errors: tuple[type[BaseException], ...],
    want_image: Callable[[int], bool] | None,
) -> Iterator[tuple[str, Record]]:
    """``(role, record)`` of one message, the same way in every container: a still image nobody
    wants is counted without decoding (``kind``: video | compressed | raw), ``decode()`` raising
    one of ``errors`` gives a BadMsg naming the message, and reading goes on."""
    if role == "image" and want_image is not None and kind != "video" and not want_image(index):
        yield role, ImageMsg(index, 0, recv_ns, kind, "")
        return
    try:
        records = decode()
    except errors as exc:
        yield (
            role,
            BadMsg(role, index, recv_ns, f"message {index} of {topic} does not decode ({type(exc).__name__}: {exc})"),
        )
        return
    for record in records:
        yield role, record


def nonempty(data: _Data) -> _Data:
    """``data``, or ValueError for a zero-length message: one BadMsg in every container (an empty
    protobuf would decode to a message of defaults, an empty CDR or ROS 1 one fails by luck)."""
    if not len(data):
        raise ValueError("the message is empty (0 bytes)")
    return data
