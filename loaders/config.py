"""Configuration of the streaming loader (frozen: a config is part of what makes an order reproducible)."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Literal


@dataclass(frozen=True)
class MixConfig:
    """Sample groups by weight: each sample comes from group g with probability w_g / sum(w).

    ``by``: group by ``dataset_id`` or ``embodiment_id``. ``weights``: group id -> weight >= 0;
    groups absent or at 0 are not sampled; a weighted id absent from the data is an error.
    ``samples_per_epoch``: samples per epoch over all ranks (default: the weighted groups' size).
    """

    by: Literal["dataset", "embodiment"]
    weights: Mapping[int, float] = field(default_factory=dict)
    samples_per_epoch: int | None = None

    def __post_init__(self) -> None:
        if self.by not in ("dataset", "embodiment"):
            raise ValueError(f"MixConfig.by must be 'dataset' or 'embodiment', got {self.by!r}")
        if not self.weights or any(w < 0 for w in self.weights.values()) or not sum(self.weights.values()) > 0:
            raise ValueError(f"MixConfig.weights must be >= 0 with a positive sum, got {dict(self.weights)}")
        if self.samples_per_epoch is not None and self.samples_per_epoch <= 0:
            raise ValueError(f"samples_per_epoch must be > 0, got {self.samples_per_epoch}")


@dataclass(frozen=True)
class StreamConfig:
    """``seed`` and the epoch fix every order. ``buffer_chunks``: decoded chunks a worker holds
    and draws samples from at random; memory per worker ~ buffer_chunks x (chunk_targets + 10) x
    135 KB (16 x 74 x 135 KB = 160 MB by default), and as much again per worker on the training
    device with the ``chunks`` transport (the ``batches`` transport holds a few batches instead).
    ``drop_remainder``: every worker of every rank gets exactly floor(N / slots) samples (equal
    step counts for DDP; up to slots - 1 samples per epoch are left out, others each epoch);
    otherwise every sample is used once and ranks differ by at most one sample per worker.
    ``on_error``: ``raise`` a :class:`~fleetdata.loaders.index.ShardReadError` naming the shard, or ``skip``
    the unreadable chunk's samples and count them."""

    seed: int = 0
    shuffle: bool = True
    buffer_chunks: int = 16
    drop_remainder: bool = False
    mix: MixConfig | None = None
    on_error: Literal["raise", "skip"] = "raise"

    def __post_init__(self) -> None:
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        if self.buffer_chunks < 1:
            raise ValueError(f"buffer_chunks must be >= 1, got {self.buffer_chunks}")
        if self.on_error not in ("raise", "skip"):
            raise ValueError(f"on_error must be 'raise' or 'skip', got {self.on_error!r}")
