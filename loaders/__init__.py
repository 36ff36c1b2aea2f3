"""PyTorch datasets over the shards written by :mod:`fleetdata.pipeline.shards.stage`.

- :class:`ShardStream` (``IterableDataset``): shuffled, worker- and rank-partitioned, mixable,
  resumable stream of samples (:mod:`fleetdata.loaders.plan` fixes every order from seed and epoch).
- :class:`ResumableLoader`: the DataLoader to train with: exact mid-epoch ``state_dict`` /
  ``load_state_dict``, and a transport for the device: on an accelerator each decoded chunk
  crosses once and the 11-frame windows are cut on the device (:mod:`fleetdata.loaders.packed`); on the
  CPU the workers cut them into recycled shared buffers (:mod:`fleetdata.loaders.batches`).
- :class:`ChunkSamples` (map-style): samples in index order, for evaluation.
"""

from fleetdata.loaders.config import MixConfig, StreamConfig
from fleetdata.loaders.index import ChunkIndex, ShardIndexError, load_index
from fleetdata.loaders.mapstyle import ChunkSamples
from fleetdata.loaders.read import ShardReadError
from fleetdata.loaders.resume import ResumableLoader
from fleetdata.loaders.stream import ShardStream

__all__ = [
    "ChunkIndex",
    "ChunkSamples",
    "MixConfig",
    "ResumableLoader",
    "ShardIndexError",
    "ShardReadError",
    "ShardStream",
    "StreamConfig",
    "load_index",
]
