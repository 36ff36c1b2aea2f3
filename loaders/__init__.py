"""PyTorch datasets over the shards written by :mod:`pipeline.shards`.

- :class:`ShardStream` (``IterableDataset``): shuffled, worker- and rank-partitioned, mixable,
  resumable stream of samples; wrap it in :class:`ResumableLoader` to checkpoint mid-epoch.
- :class:`ChunkSamples` (map-style): samples in index order, for evaluation.
"""

from loaders.config import MixConfig, StreamConfig
from loaders.index import ChunkIndex, ShardIndexError, load_index
from loaders.mapstyle import ChunkSamples
from loaders.read import ShardReadError
from loaders.resume import ResumableLoader
from loaders.stream import ShardStream

__all__ = ["ChunkIndex", "ChunkSamples", "MixConfig", "ResumableLoader", "ShardIndexError", "ShardReadError",
           "ShardStream", "StreamConfig", "load_index"]
