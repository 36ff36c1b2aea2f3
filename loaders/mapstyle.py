"""``ChunkSamples``: a map-style dataset over shards (Parquet by default), for evaluation.

Item i is the i-th sample in index order (shards in order, chunks in order, targets ascending),
the same sample dict as the stream (:func:`fleetdata.loaders.read.make_sample`) without ``worker``/``pos``.
The last decoded chunk is cached, so reading in order decodes each frame about once; random
access decodes one chunk per item. Use it with any sampler (e.g. ``DistributedSampler``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from torch.utils.data import Dataset

from fleetdata.loaders.chunks import ChunkReader
from fleetdata.loaders.index import ChunkIndex, load_index
from fleetdata.loaders.read import DecodedChunk, decode_chunk, make_sample


class ChunkSamples(Dataset[dict[str, Any]]):
    def __init__(self, sources: str | Sequence[str], split: str = "val", fmt: str | None = "parquet"):
        self.index: ChunkIndex = load_index(sources, split, fmt)
        self._starts = np.concatenate([[0], np.cumsum(self.index.n_targets, dtype=np.int64)])
        self._reader: ChunkReader | None = None  # opened lazily: one per process
        self._cached: tuple[int, DecodedChunk] | None = None

    def __len__(self) -> int:
        return int(self._starts[-1])

    def locate(self, i: int) -> tuple[int, int]:
        """(chunk, target position) of item ``i``."""
        if not 0 <= i < len(self):
            raise IndexError(f"sample {i} out of range 0..{len(self) - 1}")
        c = int(np.searchsorted(self._starts, i, side="right")) - 1
        return c, i - int(self._starts[c])

    def __getitem__(self, i: int) -> dict[str, Any]:
        c, j = self.locate(int(i))
        if self._cached is None or self._cached[0] != c:
            if self._reader is None:
                self._reader = ChunkReader(self.index)
            url = self.index.shards[self.index.shard[c]].url
            self._cached = (c, decode_chunk(self._reader.read(c), url))
        return make_sample(self._cached[1], j)

    def __getstate__(self) -> dict[str, Any]:
        # Open files and decoded frames stay in the process that made them.
        return self.__dict__ | {"_reader": None, "_cached": None}
