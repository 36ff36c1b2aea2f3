"""The core install's reader: shards written by the public per-format writers read back exactly with
numpy alone (no PyTorch, no pipeline), and a damaged shard is named.

This file is also the suite `make test-core` runs in fresh Python 3.12 and 3.13 environments that
hold only ``pip install fleetdata`` (numpy, pyarrow, fsspec, PyYAML, simplejpeg) and pytest, so it
imports nothing else: no torch, no ``tests/conftest.py`` fixtures (it runs with ``--noconftest``).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import simplejpeg

from fleetdata.loaders import (
    ChunkReader,
    ShardReadError,
    StreamConfig,
    chunk_labels,
    context_window,
    decode_frames,
    load_index,
)
from fleetdata.loaders.plan import epoch_plan
from fleetdata.schemas import layout
from fleetdata.schemas.shard_format import Chunk, chunk_key, shard_name
from fleetdata.schemas.shard_format.writer import index_bytes, shard_writer
from fleetdata.schemas.tables import CONTEXT_FRAMES, CONTEXT_TICKS, HORIZON_WAYPOINTS, IMAGE_HEIGHT, IMAGE_WIDTH

pytestmark = pytest.mark.core


def _chunk(rng: np.random.Generator, episode: int, first_tick: int, n: int, stride: int) -> Chunk:
    """A chunk of ``n`` consecutive targets with random labels and frames of one flat colour each
    (a flat JPEG decodes to within a unit of its colour)."""
    n_frames = CONTEXT_TICKS * stride + n
    colours = rng.integers(16, 240, (n_frames, 3), dtype=np.uint8)
    frames = tuple(
        simplejpeg.encode_jpeg(np.broadcast_to(c, (IMAGE_HEIGHT, IMAGE_WIDTH, 3)).copy(), quality=95) for c in colours
    )
    ep_id = f"{episode:016x}"
    targets = np.arange(first_tick + CONTEXT_TICKS * stride, first_tick + n_frames, dtype=np.int32)
    return Chunk(
        chunk_id=chunk_key(ep_id, int(targets[0])),
        episode_id=ep_id,
        dataset_id=episode % 3,
        embodiment_id=7,
        robot_instance="r1",
        split="train",
        first_tick=first_tick,
        context_stride=stride,
        frames=frames,
        target_ticks=targets,
        traj_m=rng.normal(size=(n, HORIZON_WAYPOINTS, 3)).astype(np.float32),
        traj_norm=rng.normal(size=(n, HORIZON_WAYPOINTS, 3)).astype(np.float32),
        vo=rng.normal(size=(n, CONTEXT_FRAMES - 1, 3)).astype(np.float32),
        context_distinct_frames=np.full(n, CONTEXT_FRAMES, np.int16),
        goal_xy_m=rng.normal(size=(n, 2)).astype(np.float32),
        goal_source=tuple("gps" if i % 2 else "odometry" for i in range(n)),
        stationary=rng.random(n) < 0.5,
        reversing=np.zeros(n, bool),
        near_intervention=rng.random(n) < 0.2,
        clipped=np.zeros(n, bool),
        anchor_id=rng.integers(-1, 64, n).astype(np.int16),
        scale_m=1.25,
        camera_rate_hz=20.0,
        odom_rate_hz=50.0,
    ), colours


def _write_build(root: Path, fmt: str, shards: list[list[Chunk]]) -> None:
    """A build folder holding ``shards`` (chunks per shard) of split train in format ``fmt``."""
    folder = root / layout.SHARDS.format(fmt=fmt, split="train")
    entries = []
    for i, chunks in enumerate(shards):
        writer = shard_writer(fmt, folder / shard_name(fmt, i))
        for chunk in chunks:
            writer.add(chunk)
        entries.append(writer.close())
    index = root / layout.SHARD_INDEX.format(fmt=fmt, split="train")
    index.parent.mkdir(parents=True, exist_ok=True)
    index.write_bytes(index_bytes(fmt, "train", entries))


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    rng = np.random.default_rng(0)
    made = [_chunk(rng, e, 100 * e, n, stride) for e, (n, stride) in enumerate([(3, 1), (5, 2), (2, 1), (4, 3)])]
    chunks = [c for c, _ in made]
    colours = {c.chunk_id: col for c, col in made}
    roots = {}
    for fmt in ("parquet", "wds"):
        roots[fmt] = tmp_path_factory.mktemp(fmt)
        _write_build(roots[fmt], fmt, [chunks[:3], chunks[3:]])
    return roots, chunks, colours


@pytest.mark.parametrize("fmt", ["parquet", "wds"])
def test_every_chunk_reads_back_exactly(written, fmt):
    roots, chunks, colours = written
    index = load_index(str(roots[fmt]), "train", fmt)
    assert index.n_chunks == len(chunks) and index.n_samples == sum(c.n_targets for c in chunks)
    reader = ChunkReader(index)
    try:
        for i, want in enumerate(chunks):
            got = reader.read(i)
            assert got.chunk_id == want.chunk_id and got.frames == want.frames
            for name in ("target_ticks", "traj_m", "traj_norm", "vo", "goal_xy_m", "anchor_id", "stationary"):
                np.testing.assert_array_equal(getattr(got, name), getattr(want, name))
            labels = chunk_labels(got)
            np.testing.assert_array_equal(labels["traj"], want.traj_norm)
            np.testing.assert_array_equal(labels["goal_gps"], [s == "gps" for s in want.goal_source])
            assert labels["context_stride"].tolist() == [want.context_stride] * want.n_targets
            frames = decode_frames(got.frames)
            assert frames.shape == (len(want.frames), IMAGE_HEIGHT, IMAGE_WIDTH, 3) and frames.dtype == np.uint8
            assert np.abs(frames.mean(axis=(1, 2)) - colours[want.chunk_id]).max() < 2.0
            window = context_window(got, got.n_targets - 1)
            assert len(range(len(got.frames))[window]) == CONTEXT_FRAMES
            assert range(len(got.frames))[window][-1] == len(got.frames) - 1
    finally:
        reader.close()


@pytest.mark.parametrize("drop_remainder", [False, True])
def test_the_epoch_plans_of_all_workers_cover_every_sample_once(written, drop_remainder):
    roots, chunks, _ = written
    index = load_index(str(roots["wds"]), "train", "wds")
    cfg = StreamConfig(seed=3, buffer_chunks=2, drop_remainder=drop_remainder)
    seen = []
    for slot in range(3):
        plan = epoch_plan(index, cfg, 1, slot, 3)
        seen += list(zip(plan.visit_chunk[plan.visit].tolist(), plan.target.tolist()))
    everything = {(c, t) for c, chunk in enumerate(chunks) for t in range(chunk.n_targets)}
    assert len(seen) == len(set(seen)) and set(seen) <= everything
    assert len(seen) == (len(everything) // 3 * 3 if drop_remainder else len(everything))
    assert seen != sorted(seen)  # shuffled


def test_writers_give_the_same_bytes_twice(written, tmp_path):
    roots, chunks, _ = written
    for fmt in ("parquet", "wds"):
        again = tmp_path / fmt
        _write_build(again, fmt, [chunks[:3], chunks[3:]])
        for path in sorted((roots[fmt] / "shards").rglob("*")) + sorted((roots[fmt] / fmt).rglob("*")):
            if path.is_file():
                assert (again / path.relative_to(roots[fmt])).read_bytes() == path.read_bytes(), path


@pytest.mark.parametrize("fmt", ["parquet", "wds"])
def test_a_truncated_shard_is_named(written, tmp_path, fmt):
    roots, chunks, _ = written
    root = tmp_path / "b"
    _write_build(root, fmt, [chunks])
    (shard,) = (root / layout.SHARDS.format(fmt=fmt, split="train")).iterdir()
    shard.write_bytes(shard.read_bytes()[:-100])
    reader = ChunkReader(load_index(str(root), "train", fmt))
    with pytest.raises(ShardReadError, match=shard.name):
        reader.read(0)


def test_an_index_of_garbage_is_named(tmp_path):
    index = tmp_path / layout.SHARD_INDEX.format(fmt="wds", split="train")
    index.parent.mkdir(parents=True)
    index.write_bytes(b"\x00not json")
    (tmp_path / layout.SHARDS.format(fmt="wds", split="train")).mkdir(parents=True)
    with pytest.raises(ShardReadError, match="not a readable shard index"):
        load_index(str(tmp_path), "train", "wds")
    index.write_text(json.dumps([1, 2]))
    with pytest.raises(ShardReadError, match="not an object"):
        load_index(str(tmp_path), "train", "wds")


def test_the_reader_imports_neither_torch_nor_the_pipeline(tmp_path):
    code = (
        "import sys, fleetdata.loaders, fleetdata.schemas.shard_format.writer; "
        "print(sorted(m for m in ('torch', 'av', 'cv2', 'dask', 'distributed', 'rosbags', 'ortools', 'scipy', "
        "'polars', 'matplotlib', 'fleetdata.pipeline') if m in sys.modules))"
    )
    # Not from the repository root: its fleetdata/ folder would shadow the installed package.
    out = subprocess.run([sys.executable, "-c", code], check=True, capture_output=True, text=True, cwd=tmp_path).stdout
    assert out.strip() == "[]"
