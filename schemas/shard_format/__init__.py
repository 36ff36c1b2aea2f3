"""The shard formats' contract, shared by the shards stage (:mod:`.writer`) and ``loaders/`` (:mod:`.reader`).

A *chunk* is a run of consecutive ticks of one episode: every frame from ``first_tick`` to its last
target tick (no gaps) plus the labels of each target tick in it; with ``context_stride`` s (ticks
between context frames, one value per chunk), target t's context is the 11 frames at positions
``t - first_tick - 10·s, …, t - first_tick`` (:func:`context_slice`: a plain strided slice). In
memory it is a :class:`Chunk`; on disk it is

- Parquet: one ``schemas.tables.CHUNKS`` row per chunk, **one row group per chunk** (so readers
  fetch a chunk by row-group index), data page checksums on;
- WebDataset tar: members ``<chunk_id>.json`` (ids, ticks, context stride, distinct-frame counts,
  flags, anchors, scale),
  ``<chunk_id>.{traj_m,traj_norm,vo,goal_xy_m}.npy`` (little-endian float32, shapes [n,20,3],
  [n,20,3], [n,10,3], [n,2]) and ``<chunk_id>.frame<i:04d>.jpg``; USTAR headers with mtime 0,
  uid/gid 0, mode 0644; keys are dot-free, so ``webdataset`` groups them into one sample.

Each ``<format>/<split>/`` folder holds shards only; its index lies beside the shard folders, at
``shards/<format>/<split>.index.json`` of the build (:data:`fleetdata.schemas.layout.SHARD_INDEX`,
:func:`writer.index_bytes`), so ``pyarrow.dataset``, ``polars.scan_parquet`` and
``datasets.load_dataset("parquet", ...)`` read a split folder as it is. Per shard its name,
sha256, size and counts, and per chunk ``n_targets``, ``dataset_id``, ``embodiment_id`` and, for
tars, the byte range (``offset``, ``size``) of its members and their ``crc32``. Readers address
and verify chunks through it without scanning shards.

Tar members are plain USTAR: :func:`writer.tar_member` writes one with fixed owner, mode and mtime
(equal inputs give equal archives), :func:`reader.iter_tar_members` reads a run of them back;
Python's ``tarfile`` and the ``webdataset`` library read the result like any tar.
"""

from __future__ import annotations

import re
import zlib
from dataclasses import dataclass

import numpy as np

from fleetdata.schemas.tables import CONTEXT_FRAMES, CONTEXT_TICKS, HORIZON_WAYPOINTS

FORMATS = ("parquet", "wds")
INDEX_VERSION = 1
ARRAYS = {
    "traj_m": (HORIZON_WAYPOINTS, 3),
    "traj_norm": (HORIZON_WAYPOINTS, 3),
    "vo": (CONTEXT_FRAMES - 1, 3),
    "goal_xy_m": (2,),
}
FLAGS = ("stationary", "reversing", "near_intervention", "clipped")
INT16S = ("context_distinct_frames", "anchor_id")  # per-target int16 lists
EPISODE_FLOATS = ("scale_m", "camera_rate_hz", "odom_rate_hz")  # per-chunk float32 values of its episode
MAX_FRAMES = 10_000  # per chunk: WebDataset frame member names have four digits
META = (
    "chunk_id",
    "episode_id",
    "dataset_id",
    "embodiment_id",
    "robot_instance",
    "split",
    "first_tick",
    "context_stride",
)

TAR_BLOCK = 512


def shard_name(fmt: str, index: int, group: str | None = None) -> str:
    """The ``index``-th shard file of a format folder, or of shard group ``group`` in it
    (:func:`fleetdata.schemas.layout.group_name`): group shards sort by group, then index."""
    stem = f"{index:06d}" if group is None else f"{group}-{index:06d}"
    return f"part-{stem}.parquet" if fmt == "parquet" else f"shard-{stem}.tar"


def context_slice(newest: int, stride: int) -> slice:
    """Positions in a chunk's ``frames`` of the 11 context frames ending at position ``newest``,
    ``stride`` ticks apart: newest - 10·stride, …, newest (ascending)."""
    return slice(newest - CONTEXT_TICKS * stride, newest + 1, stride)


def chunk_key(episode_id: str, first_target_tick: int) -> str:
    """The chunk id, also its WebDataset key: must stay free of dots and slashes."""
    if "." in episode_id or "/" in episode_id:
        raise ValueError(f"episode id {episode_id!r} contains '.' or '/': not usable as a WebDataset key")
    return f"{episode_id}_{first_target_tick:06d}"


SAMPLE_KEY_FORMAT = "<episode_id>_<tick:06d>"
_SAMPLE_KEY = re.compile(r"^(?P<episode_id>[^./]+)_(?P<tick>\d{6,})$")


def sample_key(episode_id: str, tick: int) -> str:
    """A sample's key, ``<episode_id>_<tick:06d>`` (the predictions files' ``sample_key``): the form
    of :func:`chunk_key`, so a chunk's id is the key of its first target."""
    return chunk_key(episode_id, tick)


def parse_sample_key(key: str) -> tuple[str, int]:
    """:func:`sample_key`'s inverse: (episode_id, tick); ValueError when ``key`` is not one."""
    found = _SAMPLE_KEY.match(key)
    if not found:
        raise ValueError(
            f"not a sample key: {key!r} (a sample key is {SAMPLE_KEY_FORMAT}, e.g. 3f2a9c01d4e5b6a7_000120)"
        )
    return found["episode_id"], int(found["tick"])


@dataclass(frozen=True, eq=False)
class Chunk:
    """One chunk in memory. Per-target arrays share their first axis ``n`` with ``target_ticks``."""

    chunk_id: str
    episode_id: str
    dataset_id: int
    embodiment_id: int
    robot_instance: str
    split: str
    first_tick: int
    context_stride: int  # ticks between consecutive context frames (>= 1)
    frames: tuple[bytes, ...]  # JPEG of tick first_tick + i
    target_ticks: np.ndarray  # int32 [n], ascending
    traj_m: np.ndarray  # float32 [n, 20, 3]
    traj_norm: np.ndarray  # float32 [n, 20, 3]
    vo: np.ndarray  # float32 [n, 10, 3]
    context_distinct_frames: np.ndarray  # int16 [n], 1..11
    goal_xy_m: np.ndarray  # float32 [n, 2]
    goal_source: tuple[str, ...]
    stationary: np.ndarray  # bool [n], and the three flags below
    reversing: np.ndarray
    near_intervention: np.ndarray
    clipped: np.ndarray
    anchor_id: np.ndarray  # int16 [n], -1 = not assigned
    scale_m: float  # a float32 value
    camera_rate_hz: float  # the episode's measured source camera rate (a float32 value)
    odom_rate_hz: float  # the episode's measured source pose rate (a float32 value)

    @property
    def n_targets(self) -> int:
        return len(self.target_ticks)

    def payload_bytes(self) -> int:
        """Bytes of frames and labels, the measure shards are cut by (the same for both formats)."""
        return sum(map(len, self.frames)) + sum(getattr(self, k).nbytes for k in ARRAYS) + 64 * self.n_targets

    def check(self) -> None:
        """Raise ValueError unless every per-target field has ``n`` entries, distinct-frame counts are
        1..11 and every target's strided context is held."""
        n = self.n_targets
        for name, shape in ARRAYS.items():
            a = getattr(self, name)
            if a.dtype != np.float32 or a.shape != (n, *shape):
                raise ValueError(
                    f"chunk {self.chunk_id}: {name} is {a.dtype}{list(a.shape)}, expected float32{[n, *shape]}"
                )
        for name in (*FLAGS, *INT16S, "goal_source"):
            if len(getattr(self, name)) != n:
                raise ValueError(f"chunk {self.chunk_id}: {name} has {len(getattr(self, name))} entries, expected {n}")
        distinct = self.context_distinct_frames
        if np.any(distinct < 1) or np.any(distinct > CONTEXT_FRAMES):
            raise ValueError(
                f"chunk {self.chunk_id}: context_distinct_frames {distinct.tolist()} not all in 1..{CONTEXT_FRAMES}"
            )
        if not isinstance(self.context_stride, int) or self.context_stride < 1:
            raise ValueError(f"chunk {self.chunk_id}: context_stride {self.context_stride!r} is not an int >= 1")
        rel = self.target_ticks.astype(np.int64) - self.first_tick
        if (
            n == 0
            or rel[0] < CONTEXT_TICKS * self.context_stride
            or np.any(np.diff(rel) <= 0)
            or rel[-1] != len(self.frames) - 1
        ):
            raise ValueError(
                f"chunk {self.chunk_id}: target ticks {self.target_ticks.tolist()} at context stride "
                f"{self.context_stride} do not fit {len(self.frames)} frames from tick {self.first_tick}"
            )


def crc32(data: bytes) -> int:
    """The unsigned CRC-32 that the shard index records over each chunk's run of tar members."""
    return zlib.crc32(data) & 0xFFFFFFFF
