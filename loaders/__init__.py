"""Readers of the shards written by :mod:`fleetdata.pipeline.shards.stage`.

Without PyTorch (numpy and pyarrow only; ``pip install fleetdata``):

- :func:`load_index` / :class:`ChunkIndex`: every chunk of a split, from one or more builds.
- :class:`ChunkReader`: chunk i of an index, checked; :func:`decode_frames`, :func:`chunk_labels`
  and :func:`context_window` turn it into numpy frames, labels and context windows.

PyTorch datasets (``pip install 'fleetdata[torch]'``, or any torch already installed; imported
on first use, so the names above work without torch):

- :class:`ShardStream` (``IterableDataset``): shuffled, worker- and rank-partitioned, mixable,
  resumable stream of samples (:mod:`fleetdata.loaders.plan` fixes every order from seed and epoch).
- :class:`ResumableLoader`: the DataLoader to train with: exact mid-epoch ``state_dict`` /
  ``load_state_dict``, and a transport for the device: on an accelerator each decoded chunk
  crosses once and the 11-frame windows are cut on the device (:mod:`fleetdata.loaders.packed`); on the
  CPU the workers cut them into recycled shared buffers (:mod:`fleetdata.loaders.batches`).
- :class:`ChunkSamples` (map-style): samples in index order, for evaluation.
"""

from importlib import import_module
from typing import TYPE_CHECKING, Any

from fleetdata.loaders.chunks import ChunkReader, chunk_labels, context_window, decode_frames
from fleetdata.loaders.config import MixConfig, StreamConfig
from fleetdata.loaders.index import ChunkIndex, ShardIndexError, ShardReadError, load_index

if TYPE_CHECKING:  # the torch names' types, for checkers; at run time __getattr__ imports them
    from fleetdata.loaders.mapstyle import ChunkSamples
    from fleetdata.loaders.resume import ResumableLoader
    from fleetdata.loaders.stream import ShardStream

_TORCH_NAMES = {
    "ChunkSamples": "fleetdata.loaders.mapstyle",
    "ResumableLoader": "fleetdata.loaders.resume",
    "ShardStream": "fleetdata.loaders.stream",
}


def __getattr__(name: str) -> Any:
    module = _TORCH_NAMES.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    try:
        return getattr(import_module(module), name)
    except ModuleNotFoundError as exc:
        if exc.name != "torch":
            raise
        raise ImportError(
            f"fleetdata.loaders.{name} needs PyTorch, which is not installed: pip install 'fleetdata[torch]'"
        ) from exc


__all__ = [
    "ChunkIndex",
    "ChunkReader",
    "ChunkSamples",
    "MixConfig",
    "ResumableLoader",
    "ShardIndexError",
    "ShardReadError",
    "ShardStream",
    "StreamConfig",
    "chunk_labels",
    "context_window",
    "decode_frames",
    "load_index",
]
