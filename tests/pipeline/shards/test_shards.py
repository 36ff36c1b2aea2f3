"""Shards stage: chunking, both formats, determinism, exclusion of incomplete contexts."""

from __future__ import annotations

import hashlib
import io
import json
import tarfile
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import webdataset as wds
from hypothesis import given, settings
from hypothesis import strategies as st

from fleetdata.pipeline.sample_data.synthetic_shards import SyntheticEpisode, episode_id, write_synthetic
from fleetdata.pipeline.shards.stage import MISSING_STRIDED, plan_chunks, write_shards
from fleetdata.schemas.shard_format import context_slice
from fleetdata.schemas.shard_format.reader import chunk_from_members, chunks_from_table
from fleetdata.schemas.validate import validate_parquet

MISSING = (30, 31, 55)  # frames lost in episode 1 (e.g. undecodable)


def _episodes() -> list[SyntheticEpisode]:
    return [
        SyntheticEpisode(episode_id(7, 0), 130, 0, 0),
        SyntheticEpisode(episode_id(7, 1), 150, 1, 1, missing_ticks=MISSING),
        SyntheticEpisode(episode_id(7, 2), 120, 1, 1, split="val"),
        SyntheticEpisode(episode_id(7, 3), 140, 2, 1),
    ]


@pytest.fixture(scope="module")
def src(tmp_path_factory) -> Path:
    return write_synthetic(tmp_path_factory.mktemp("shard_src"), _episodes(), seed=7)


def _write(src: Path, out: Path, **kw):
    return write_shards(src / "frames", src / "samples", out, "train", **({"chunk_targets": 16} | kw))


def _source_samples(src: Path, split: str = "train") -> pa.Table:
    t = pa.concat_tables(pq.read_table(p) for p in sorted((src / "samples").glob("*.parquet")))
    return t.filter(pa.compute.equal(t.column("split"), split))


def _tar_chunks(path: Path):
    """Chunks of a tar read with the standard library's reader (independent of ours)."""
    by_key: dict[str, dict] = {}
    with tarfile.open(path) as tar:
        for m in tar.getmembers():
            by_key.setdefault(m.name.split(".", 1)[0], {})[m.name] = tar.extractfile(m).read()
    return [chunk_from_members(m, k) for k, m in by_key.items()]


def test_chunks_hold_every_complete_target_once_with_exact_labels(src, tmp_path):
    report = _write(src, tmp_path)
    samples = _source_samples(src)
    frames = {p.stem: pq.read_table(p) for p in (src / "frames").glob("*.parquet")}
    have = {e: set(t.column("tick").to_pylist()) for e, t in frames.items()}
    complete = [
        all(t - k in have[e] for k in range(11))
        for e, t in zip(samples.column("episode_id").to_pylist(), samples.column("tick").to_pylist())
    ]
    want = samples.filter(pa.array(complete))
    # Episode 1 loses the targets whose context holds tick 30, 31 or 55: t in 30..41 and 55..65.
    assert report.excluded == {episode_id(7, 1): 12 + 11}
    assert [(s.episode_id, s.first_tick, s.last_tick, s.n_targets) for s in report.excluded_spans] == [
        (episode_id(7, 1), 30, 41, 12),
        (episode_id(7, 1), 55, 65, 11),
    ]
    ep = samples.filter(pa.compute.equal(samples.column("episode_id"), episode_id(7, 1)))
    t_ns = dict(zip(ep.column("tick").to_pylist(), ep.column("t_ns").to_pylist()))
    assert [(s.t_start_ns, s.t_end_ns) for s in report.excluded_spans] == [(t_ns[30], t_ns[41]), (t_ns[55], t_ns[65])]
    assert report.n_samples == want.num_rows == samples.num_rows - 23

    rows = {(r["episode_id"], r["tick"]): r for r in want.to_pylist()}
    for fmt in ("parquet", "wds"):
        seen = []
        for info in [s for s in report.shards if s.format == fmt]:
            path = tmp_path / info.path
            chunks = chunks_from_table(pq.read_table(path)) if fmt == "parquet" else _tar_chunks(path)
            assert sum(c.n_targets for c in chunks) == info.n_samples and len(chunks) == info.n_chunks
            for c in chunks:
                assert len(c.frames) <= 16 + 10 and c.n_targets <= 16
                jpeg_of = dict(
                    zip(
                        frames[c.episode_id].column("tick").to_pylist(), frames[c.episode_id].column("jpeg").to_pylist()
                    )
                )
                assert list(c.frames) == [jpeg_of[c.first_tick + i] for i in range(len(c.frames))]
                for j, t in enumerate(c.target_ticks.tolist()):
                    row = rows[(c.episode_id, t)]
                    seen.append((c.episode_id, t))
                    for name, got in (
                        ("traj_m", c.traj_m),
                        ("traj_norm", c.traj_norm),
                        ("vo", c.vo),
                        ("goal_xy_m", c.goal_xy_m),
                    ):
                        assert np.array_equal(
                            np.asarray(row[name], np.float32).view(np.uint32), got[j].reshape(-1).view(np.uint32)
                        ), name
                    assert c.goal_source[j] == row["goal_source"]
                    assert [
                        bool(getattr(c, f)[j]) for f in ("stationary", "reversing", "near_intervention", "clipped")
                    ] == [row[f] for f in ("stationary", "reversing", "near_intervention", "clipped")]
                    assert int(c.anchor_id[j]) == (-1 if row["anchor_id"] is None else row["anchor_id"])
                    assert (c.dataset_id, c.embodiment_id, c.split) == (
                        row["dataset_id"],
                        row["embodiment_id"],
                        "train",
                    )
                    assert np.float32(c.scale_m) == np.float32(row["scale_m"])
        assert sorted(seen) == sorted(rows), fmt


def test_output_is_byte_identical_and_hashes_are_right(src, tmp_path):
    a, b = _write(src, tmp_path / "a", shard_bytes=1_000_000), _write(src, tmp_path / "b", shard_bytes=1_000_000)
    assert a.shards == b.shards and len(a.shards) > 2
    for info in a.shards:
        data = (tmp_path / "a" / info.path).read_bytes()
        assert data == (tmp_path / "b" / info.path).read_bytes()
        assert hashlib.sha256(data).hexdigest() == info.sha256 and len(data) == info.bytes
    for index in a.indexes:
        assert (tmp_path / "a" / index).read_bytes() == (tmp_path / "b" / index).read_bytes()
    assert not list((tmp_path / "a").rglob("*.tmp"))  # atomic writes leave no temporaries
    with tarfile.open(tmp_path / "a" / "wds/train/shard-000000.tar") as tar:
        infos = tar.getmembers()
    assert {(m.mtime, m.uid, m.gid, m.uname, m.gname, m.mode) for m in infos} == {(0, 0, 0, "", "", 0o644)}


def test_webdataset_library_reads_the_tars(src, tmp_path):
    report = _write(src, tmp_path, shard_bytes=1_000_000)
    tars = [str(tmp_path / s.path) for s in report.shards if s.format == "wds"]
    samples = list(wds.WebDataset(tars, shardshuffle=False))
    assert len(samples) == report.n_chunks
    for s in samples:
        assert "." not in s["__key__"]
        meta = json.loads(s["json"])
        assert meta["chunk_id"] == s["__key__"]
        assert np.load(io.BytesIO(s["traj_m.npy"])).shape == (len(meta["target_ticks"]), 20, 3)
        assert sum(k.endswith(".jpg") for k in s) == meta["n_frames"]


def test_shards_cut_by_size_same_chunks_in_both_formats_and_stale_files_go(src, tmp_path):
    small = _write(src, tmp_path, shard_bytes=800_000)
    by_fmt = {f: [s for s in small.shards if s.format == f] for f in ("parquet", "wds")}
    assert len(by_fmt["wds"]) > 3
    assert [s.n_chunks for s in by_fmt["wds"]] == [s.n_chunks for s in by_fmt["parquet"]]
    assert sum(s.n_samples for s in by_fmt["wds"]) == small.n_samples
    for s in by_fmt["parquet"]:
        assert validate_parquet(tmp_path / s.path, "chunks") == s.n_chunks
        assert pq.ParquetFile(tmp_path / s.path).metadata.num_row_groups == s.n_chunks
        # JPEG payload per shard stays within the budget plus one chunk (26 frames of ~14 KB).
        assert (
            sum(
                map(
                    len,
                    pq.read_table(tmp_path / s.path, columns=["frames"])
                    .column("frames")
                    .combine_chunks()
                    .flatten()
                    .to_pylist(),
                )
            )
            < 800_000
        )
    big = _write(src, tmp_path, shard_bytes=1 << 30)
    assert [p.name for p in sorted((tmp_path / "wds/train").glob("*.tar"))] == ["shard-000000.tar"]
    assert [p.name for p in sorted((tmp_path / "parquet/train").glob("*.parquet"))] == ["part-000000.parquet"]
    assert big.n_samples == small.n_samples


def test_tables_in_memory_give_the_same_shards_and_splits_stay_apart(src, tmp_path):
    from_dirs = _write(src, tmp_path / "dirs")
    frames = {p.stem: pq.read_table(p) for p in (src / "frames").glob("*.parquet")}
    samples = [pq.read_table(p) for p in sorted((src / "samples").glob("*.parquet"))]
    from_tables = write_shards(frames, samples, tmp_path / "tables", "train", chunk_targets=16)
    assert from_tables.shards == from_dirs.shards
    halves = [samples[0].slice(0, 5), samples[0].slice(5)]
    with pytest.raises(ValueError, match="more than one table"):
        write_shards(frames, halves, tmp_path / "halves", "train")
    val = write_shards(frames, samples, tmp_path / "tables", "val", chunk_targets=16)
    assert val.n_samples == _source_samples(src, "val").num_rows
    assert (tmp_path / "tables/wds/val/shard-000000.tar").exists()
    assert (tmp_path / "tables/wds/train/shard-000000.tar").exists()


def test_an_episode_without_frames_is_excluded_and_counted(src, tmp_path):
    frames = {p.stem: pq.read_table(p) for p in (src / "frames").glob("*.parquet")}
    lost = episode_id(7, 0)
    del frames[lost]
    report = write_shards(frames, [pq.read_table(p) for p in (src / "samples").glob("*.parquet")], tmp_path, "train")
    n = pq.read_table(src / "samples" / f"{lost}.parquet").num_rows
    assert report.excluded[lost] == n
    assert [(s.n_targets, s.why) for s in report.excluded_spans if s.episode_id == lost] == [
        (n, "the episode has no frames")
    ]


@settings(max_examples=200, deadline=None)
@given(
    st.lists(st.booleans(), min_size=1, max_size=120), st.integers(1, 12), st.integers(1, 3), st.integers(0, 2**32 - 1)
)
def test_plan_chunks_covers_complete_targets_once_with_gapless_frames(present, chunk_targets, stride, seed):
    frame_ticks = np.flatnonzero(present)
    rng = np.random.default_rng(seed)
    targets = np.flatnonzero(rng.random(len(present)) < 0.6)
    groups, excluded = plan_chunks(frame_ticks, targets, chunk_targets, stride)
    have = set(frame_ticks.tolist())
    # A chunk holds every tick from its first frame: a target needs every frame of t-10·s..t.
    complete = {i for i, t in enumerate(targets) if all(t - k in have for k in range(10 * stride + 1))}
    assert set(excluded.tolist()) == set(range(len(targets))) - complete
    assert sorted(i for g in groups for i in g.tolist()) == sorted(complete)
    for g in groups:
        ticks = targets[g]
        assert len(g) <= chunk_targets and ticks[-1] - ticks[0] < chunk_targets
        assert all(t in have for t in range(ticks[0] - 10 * stride, ticks[-1] + 1))


STRIDED_MISSING = 60  # a frame lost in the stride-3 episode


def _strided_episodes() -> list[SyntheticEpisode]:
    return [
        SyntheticEpisode(episode_id(9, 0), 160, 3, 1, missing_ticks=(STRIDED_MISSING,), context_stride=3),
        SyntheticEpisode(episode_id(9, 1), 130, 0, 0),
        SyntheticEpisode(episode_id(9, 2), 140, 4, 1, context_stride=2),
    ]


def test_strided_chunks_start_10_strides_before_and_carry_the_stride_in_both_formats(tmp_path):
    src = write_synthetic(tmp_path / "src", _strided_episodes(), seed=9)
    report = _write(src, tmp_path / "out")
    ep = episode_id(9, 0)
    # Targets 30..78 of the stride-3 episode; tick 60 lies in the 0.5·3 s span of targets 60..90.
    assert report.excluded == {ep: 78 - 60 + 1}
    assert [(s.first_tick, s.last_tick, s.why) for s in report.excluded_spans] == [(60, 78, MISSING_STRIDED)]
    samples = _source_samples(src)
    rows = {(r["episode_id"], r["tick"]): r for r in samples.to_pylist()}
    frames = {p.stem: pq.read_table(p) for p in (src / "frames").glob("*.parquet")}
    jpeg_of = {e: dict(zip(t.column("tick").to_pylist(), t.column("jpeg").to_pylist())) for e, t in frames.items()}
    for fmt in ("parquet", "wds"):
        seen = []
        for info in [s for s in report.shards if s.format == fmt]:
            path = tmp_path / "out" / info.path
            if fmt == "parquet":
                assert validate_parquet(path, "chunks") == info.n_chunks
            for c in chunks_from_table(pq.read_table(path)) if fmt == "parquet" else _tar_chunks(path):
                s = rows[(c.episode_id, int(c.target_ticks[0]))]["context_stride"]
                assert c.context_stride == s and c.first_tick == c.target_ticks[0] - 10 * s
                assert list(c.frames) == [jpeg_of[c.episode_id][c.first_tick + i] for i in range(len(c.frames))]
                for j, t in enumerate(c.target_ticks.tolist()):
                    window = c.frames[context_slice(t - c.first_tick, s)]
                    assert list(window) == [jpeg_of[c.episode_id][k] for k in range(t - 10 * s, t + 1, s)]
                    assert int(c.context_distinct_frames[j]) == rows[(c.episode_id, t)]["context_distinct_frames"]
                    seen.append((c.episode_id, t))
        assert sorted(seen) == sorted(k for k in rows if not (k[0] == ep and 60 <= k[1] <= 78)), fmt
    assert {s["context_stride"] for s in rows.values()} == {1, 2, 3}


def test_a_chunk_checks_its_stride_and_distinct_frame_counts(src, tmp_path):
    report = _write(src, tmp_path)
    chunk = chunks_from_table(pq.read_table(tmp_path / report.shards[0].path))[0]
    chunk.check()
    with pytest.raises(ValueError, match="context stride 2 do not fit"):
        replace(chunk, context_stride=2).check()  # its first target is only 10 ticks in
    with pytest.raises(ValueError, match="context_stride 0"):
        replace(chunk, context_stride=0).check()
    with pytest.raises(ValueError, match="context_distinct_frames"):
        replace(chunk, context_distinct_frames=np.full(chunk.n_targets, 12, np.int16)).check()
