"""A chunk as PyTorch tensors: its frames decoded once, then cut into samples.

Chunks come from :class:`fleetdata.loaders.chunks.ChunkReader` (numpy only; checks and errors there).
:func:`decode_chunk` decodes every frame once into ``uint8 [F, 3, 128, 352]`` (RGB) held in
channels-last memory (``[F, 128, 352, 3]`` underneath, what the JPEG decoder writes, so no
transposing copy; ``.contiguous()`` gives CHW memory, convolutions take either);
:func:`make_sample` is then a view of the 11 context frames (a strided slice of the chunk's
frames, :func:`context_window`) plus that target's labels.

Sample (tensors; frames REP-103, robot frame at the target tick):
``obs`` uint8 [11, 3, 128, 352] (ticks t-10·s, t-9·s, …, t with s = ``context_stride``; channels-last
memory), ``traj`` float32 [20, 3] (normalised), ``traj_m`` float32 [20, 3] (m, m, rad), ``vo`` float32
[10, 3] (between consecutive context frames), ``goal`` float32 [2] (m), ``scale`` float32 (m),
``anchor_id`` / ``dataset_id`` / ``embodiment_id`` / ``tick`` int64, ``context_stride`` int64 (ticks
between context frames) and ``context_distinct_frames`` int64 (distinct camera frames among the 11:
filter or weight on it where a slow camera repeats frames), ``camera_rate_hz`` / ``odom_rate_hz``
float32 (the episode's source camera and pose rates: a 2 Hz source's waypoints are interpolated),
``obs_mask`` bool [11], ``traj_mask`` bool [20] (all true: incomplete windows are never
written), ``anchor_mask`` (anchor assigned), ``goal_gps``, ``stationary``, ``reversing``,
``near_intervention``, ``clipped`` bool, ``episode_id`` str.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from fleetdata.loaders.chunks import LabelLayout, chunk_labels, context_window, decode_frames, label_rows
from fleetdata.loaders.index import ShardReadError
from fleetdata.schemas.shard_format import Chunk
from fleetdata.schemas.tables import IMAGE_HEIGHT, IMAGE_WIDTH


@dataclass(frozen=True, eq=False)
class DecodedChunk:
    """A chunk with its frames decoded and labels as tensors (shared by its samples)."""

    chunk: Chunk
    frames: torch.Tensor  # uint8 [F, 3, H, W], channels-last memory
    labels: dict[str, torch.Tensor]  # per-target tensors, first axis = target (views of ``rows``)
    rows: dict[str, np.ndarray]  # the same labels as one [n_targets, width] array per dtype
    layout: LabelLayout  # where each label sits in ``rows``


def new_frames(shape: tuple[int, ...], shared: bool) -> torch.Tensor:
    """An uninitialised uint8 tensor of ``shape``, in shared memory if ``shared`` (made there:
    ``share_memory_`` on a private tensor would copy it over, touching every page twice).
    Private memory comes from numpy, which asks for transparent huge pages (``torch.empty`` does
    not): a 2 MB page faults once instead of 512 times and copies out of it miss the TLB less."""
    if not shared:
        return torch.from_numpy(np.empty(shape, np.uint8))
    storage = torch.UntypedStorage._new_shared(math.prod(shape))  # type: ignore[no-untyped-call]  # torch leaves it unannotated
    return torch.empty(0, dtype=torch.uint8).set_(storage).view(shape)


def channels_first(hwc: torch.Tensor) -> torch.Tensor:
    """uint8 [..., H, W, 3] -> the same memory viewed as [..., 3, H, W] (channels last)."""
    return hwc.movedim(-1, -3)


def label_views(rows: Mapping[str, torch.Tensor], layout: LabelLayout) -> dict[str, torch.Tensor]:
    """The labels laid out by ``layout`` in ``rows`` (one [n, width] tensor per dtype, as
    :func:`label_rows` makes them) as [n, ...] views of those tensors."""
    # Host tensors are cut as numpy views: about 20 labels per batch, every batch, in the
    # training process, and a numpy slice costs far less per call than a torch one.
    host = {dtype: g.numpy() for dtype, g in rows.items() if g.device.type == "cpu"}
    out = {}
    for name, dtype, shape, col in layout:
        width = math.prod(shape)
        if dtype in host:
            group = host[dtype]
            out[name] = torch.from_numpy(group[:, col : col + width].reshape(len(group), *shape))
        else:
            tensor = rows[dtype]
            out[name] = tensor[:, col : col + width].reshape(len(tensor), *shape)
    return out


def decode_chunk(
    chunk: Chunk, where: str = "", shared: bool = False, alloc: Callable[[int], torch.Tensor] | None = None
) -> DecodedChunk:
    """Decode every frame of ``chunk`` once; ``where`` (the shard) goes into error messages.
    ``shared``: decode straight into shared memory, where a DataLoader worker's tensors must go
    anyway (saves a copy and fresh private pages per chunk). ``alloc(F)``: where to decode
    instead, a uint8 [F, 128, 352, 3] tensor (recycled buffers, :class:`fleetdata.loaders.packed.FrameBuffers`)."""
    shape = (len(chunk.frames), IMAGE_HEIGHT, IMAGE_WIDTH, 3)
    if alloc is not None:
        hwc = alloc(shape[0])
        if tuple(hwc.shape) != shape or hwc.dtype != torch.uint8:
            raise ValueError(f"alloc({shape[0]}) gave {tuple(hwc.shape)} {hwc.dtype}, expected {shape} uint8")
    else:
        hwc = new_frames(shape, shared)
    try:
        decode_frames(chunk.frames, hwc.numpy())
    except ValueError as exc:
        raise ShardReadError(f"shard {where}: chunk {chunk.chunk_id}: {exc}") from exc
    rows, layout = label_rows(chunk_labels(chunk))  # label_rows copies: labels may be read-only views
    labels = label_views({dtype: torch.from_numpy(r) for dtype, r in rows.items()}, layout)
    return DecodedChunk(chunk, channels_first(hwc), labels, rows, layout)


def make_sample(d: DecodedChunk, j: int) -> dict[str, Any]:
    """Sample of target ``j`` of a decoded chunk (module docstring); ``obs`` is a view of its frames."""
    sample: dict[str, Any] = {name: value[j] for name, value in d.labels.items()}
    sample["obs"] = d.frames[context_window(d.chunk, j)]
    sample["episode_id"] = d.chunk.episode_id
    return sample
