"""PyTorch loading of preference pairs (``preferences/pairs/*.parquet``, PREFERENCE_PAIRS rows).

- :class:`PreferencePairs` (map-style ``Dataset``): pair i -> :class:`PreferenceSample`
  ``(obs, x_plus, x_plus_valid, x_minus, h_plus, h_minus)``: ``obs`` uint8 [11, 3, 128, 352]
  (RGB, channels-last memory, ticks t-10 … t), ``x_plus`` / ``x_minus`` float32 [20, 3] (dx, dy,
  dθ in the robot frame at t; metres and radians, or normalised — xy / scale clipped to [-1, 1],
  dθ / π — when ``scale_m`` is given), ``x_plus_valid`` bool [20] (the waypoints of x+ the human
  drove, up to the hand-back; x+ is 0 elsewhere, so a loss on x+ must be masked with it),
  ``h_plus`` / ``h_minus`` int64 (anchor ids, -1 = unassigned). Pairs are numbered in file-name
  order, then row order; a pair is read from its Parquet row group (files are written with small
  row groups), with a small per-process cache of row groups.
- :class:`PreferenceLoader`: a ``DataLoader`` over it with a seeded shuffle, a rank split and
  exact mid-epoch resume. Epoch e's order is a permutation of all pairs seeded by (seed, e); rank
  r of R takes positions r, r+R, … of it (ranks differ by at most one pair, and every pair is seen
  exactly once per epoch across ranks; with ``drop_remainder`` the permutation is first cut to a
  multiple of R, so every rank has the same number of pairs and batches, as DDP needs, and up to
  R - 1 pairs, different ones each epoch, sit the epoch out); its batches are consecutive runs of that
  list, spread over the DataLoader's worker processes (each batch is fetched by one worker and
  batches come back in order). ``state_dict()`` = (epoch, pairs the loop has received) plus what
  it must match (data fingerprint, seed, shuffle, drop_remainder, rank, world size); after ``load_state_dict``
  iteration continues with exactly the batches an uninterrupted run would have given (same batch
  size). A run to the end advances the epoch; an abandoned one (``break``) continues where it
  stopped.
"""

from __future__ import annotations

import hashlib
import os
from collections import OrderedDict
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import numpy.typing as npt
import pyarrow.parquet as pq
import torch
from torch.utils.data import DataLoader, Dataset

from fleetdata.loaders.chunks import decode_frames
from fleetdata.loaders.read import channels_first
from fleetdata.loaders.stream import resolve_rank
from fleetdata.schemas.tables import CONTEXT_FRAMES, HORIZON_WAYPOINTS
from fleetdata.schemas.trajectory import normalize_traj

_COLUMNS = ["context_frames", "x_plus_m", "x_plus_valid", "x_minus_m", "h_plus", "h_minus"]
_UNSUPPORTED = ("sampler", "batch_sampler", "shuffle", "drop_last", "persistent_workers")


class PreferenceSample(NamedTuple):
    """One pair (or, from :class:`PreferenceLoader`, a batch: each field stacked on a first axis)."""

    obs: torch.Tensor
    x_plus: torch.Tensor
    x_plus_valid: torch.Tensor  # bool [20]: waypoints of x_plus the human drove
    x_minus: torch.Tensor
    h_plus: torch.Tensor
    h_minus: torch.Tensor


def _pair_files(source: str | Path | Sequence[str | Path]) -> list[Path]:
    """Pair files: an explicit list, or a preferences folder (its ``pairs/``), or a folder of them."""
    if isinstance(source, (str, Path)):
        root = Path(source)
        folder = root / "pairs" if (root / "pairs").is_dir() else root
        return sorted(folder.glob("*.parquet"))
    return [Path(p) for p in source]


def decode_context(jpegs: Sequence[bytes], pair_id: str) -> torch.Tensor:
    """11 JPEGs -> uint8 [11, 3, 128, 352] RGB (channels-last memory, as :mod:`fleetdata.loaders.read`);
    ValueError naming the pair if any is missing or wrong."""
    if len(jpegs) != CONTEXT_FRAMES:
        raise ValueError(
            f"pair {pair_id} has {len(jpegs)} context frames, expected {CONTEXT_FRAMES} "
            f"(were the pairs built without a frames folder?)"
        )
    try:
        return channels_first(torch.from_numpy(decode_frames(jpegs)))
    except ValueError as exc:
        raise ValueError(f"pair {pair_id}: context {exc}") from None


class PreferencePairs(Dataset[PreferenceSample]):
    """Preference pairs of ``source`` (a preferences folder, a folder of pair files, or a list of
    files); see the module docstring. ``cache_row_groups``: row groups held per process."""

    def __init__(
        self, source: str | Path | Sequence[str | Path], *, scale_m: float | None = None, cache_row_groups: int = 4
    ):
        if scale_m is not None and not scale_m > 0:
            raise ValueError(f"scale_m must be positive, got {scale_m}")
        self.files = _pair_files(source)
        self.scale_m, self.cache_row_groups = scale_m, cache_row_groups
        where, ids, sizes = [], [], []
        for f, path in enumerate(self.files):
            meta = pq.ParquetFile(path).metadata
            for g in range(meta.num_row_groups):
                where += [(f, g, r) for r in range(meta.row_group(g).num_rows)]
            ids += pq.read_table(path, columns=["pair_id"]).column("pair_id").to_pylist()
            sizes.append(path.stat().st_size)
        self._where = np.array(where, np.int64).reshape(-1, 3)
        self.pair_ids: list[str] = ids
        h = hashlib.sha256(repr(sizes).encode())
        for pid in ids:
            h.update(pid.encode() + b"\0")
        self._fingerprint = h.hexdigest()[:16]
        self._cache: OrderedDict[tuple[int, int], dict[str, Any]] = OrderedDict()  # (file, row group) -> columns
        self._pid = os.getpid()

    def fingerprint(self) -> str:
        """Identity of the data (pair ids, order, file sizes): a resume state only fits the same."""
        return self._fingerprint

    def __len__(self) -> int:
        return len(self._where)

    def __getstate__(self) -> dict[str, Any]:
        return self.__dict__ | {"_cache": OrderedDict()}  # open files stay in their process

    def _row_group(self, f: int, g: int) -> dict[str, Any]:
        if self._pid != os.getpid():  # forked into a worker: do not share the parent's open files
            self._cache, self._pid = OrderedDict(), os.getpid()
        key = (f, g)
        if key in self._cache:
            self._cache.move_to_end(key)
            return self._cache[key]
        table = pq.ParquetFile(self.files[f]).read_row_group(g, columns=_COLUMNS)
        self._cache[key] = {name: table.column(name) for name in _COLUMNS}
        while len(self._cache) > self.cache_row_groups:
            self._cache.popitem(last=False)
        return self._cache[key]

    def _traj(self, flat: npt.ArrayLike) -> torch.Tensor:
        a = np.asarray(flat, np.float64).reshape(HORIZON_WAYPOINTS, 3)
        return torch.from_numpy((normalize_traj(a, self.scale_m) if self.scale_m else a).astype(np.float32))

    def __getitem__(self, i: int) -> PreferenceSample:
        f, g, r = (int(v) for v in self._where[i])
        cols = self._row_group(f, g)
        return PreferenceSample(
            decode_context(cols["context_frames"][r].as_py(), self.pair_ids[i]),
            self._traj(cols["x_plus_m"][r].values.to_numpy()),
            torch.from_numpy(cols["x_plus_valid"][r].values.to_numpy(zero_copy_only=False).astype(bool)),
            self._traj(cols["x_minus_m"][r].values.to_numpy()),
            torch.tensor(cols["h_plus"][r].as_py(), dtype=torch.int64),
            torch.tensor(cols["h_minus"][r].as_py(), dtype=torch.int64),
        )


def rank_order(
    n: int, seed: int, epoch: int, rank: int, world_size: int, shuffle: bool = True, drop_remainder: bool = False
) -> np.ndarray:
    """Indices of the pairs rank ``rank`` of ``world_size`` visits in ``epoch``, in order."""
    order = np.random.default_rng([seed, epoch]).permutation(n) if shuffle else np.arange(n)
    if drop_remainder:
        order = order[: n - n % world_size]
    return order[rank::world_size]


class PreferenceLoader:
    """``DataLoader`` over a :class:`PreferencePairs` with seeded shuffle, rank split and exact
    resume (module docstring). Yields :class:`PreferenceSample` batches. Extra keyword arguments go
    to ``DataLoader`` (``pin_memory``, ``prefetch_factor``, ...), except those that would change
    which pairs come when."""

    def __init__(
        self,
        dataset: PreferencePairs,
        batch_size: int = 32,
        *,
        seed: int = 0,
        shuffle: bool = True,
        rank: int | None = None,
        world_size: int | None = None,
        num_workers: int = 0,
        drop_remainder: bool = False,
        **kwargs: Any,
    ):
        bad = [k for k in _UNSUPPORTED if k in kwargs]
        if bad:
            raise ValueError(f"PreferenceLoader does not support {', '.join(bad)}")
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.dataset, self.batch_size, self.seed, self.shuffle = dataset, batch_size, seed, shuffle
        self.drop_remainder = drop_remainder
        self.rank, self.world_size = resolve_rank(rank, world_size)
        self.num_workers, self.kwargs = num_workers, kwargs
        self._epoch, self._consumed = 0, 0

    @property
    def epoch(self) -> int:
        return self._epoch

    def set_epoch(self, epoch: int) -> None:
        """Select the epoch; another epoch than the current one starts from its beginning."""
        if epoch != self._epoch:
            self._epoch, self._consumed = epoch, 0

    def order(self) -> np.ndarray:
        """This rank's pair indices for the current epoch."""
        return self._order(self._epoch)

    def _order(self, epoch: int) -> np.ndarray:
        return rank_order(
            len(self.dataset), self.seed, epoch, self.rank, self.world_size, self.shuffle, self.drop_remainder
        )

    def __len__(self) -> int:
        """Batches per epoch on this rank."""
        return -(-len(self.order()) // self.batch_size)

    def state_dict(self) -> dict[str, Any]:
        return {
            "epoch": self._epoch,
            "consumed": self._consumed,
            "seed": self.seed,
            "shuffle": self.shuffle,
            "drop_remainder": self.drop_remainder,
            "rank": self.rank,
            "world_size": self.world_size,
            "data": self.dataset.fingerprint(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        mine = self.state_dict()
        for key in ("seed", "shuffle", "drop_remainder", "rank", "world_size", "data"):
            if state.get(key, False if key == "drop_remainder" else None) != mine[key]:
                raise ValueError(f"resume state is for {key}={state[key]!r}, this loader has {mine[key]!r}")
        consumed = int(state["consumed"])
        if not 0 <= consumed <= len(self._order(int(state["epoch"]))):
            raise ValueError(f"malformed resume state: consumed={consumed}")
        self._epoch, self._consumed = int(state["epoch"]), consumed

    def __iter__(self) -> Iterator[PreferenceSample]:
        rest = self.order()[self._consumed :].tolist()
        batches = [rest[i : i + self.batch_size] for i in range(0, len(rest), self.batch_size)]
        loader = DataLoader(self.dataset, batch_sampler=batches, num_workers=self.num_workers, **self.kwargs)
        for batch in loader:
            self._consumed += len(batch.h_plus)  # counted on receipt: prefetched batches are not consumed
            yield batch
        self._epoch, self._consumed = self._epoch + 1, 0
