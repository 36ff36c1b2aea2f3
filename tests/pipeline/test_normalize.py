"""Normalisation: mergeable stats, scales (data, config, frozen), samples rows and incrementality.

``_build`` runs the three steps exactly as the DAG wires them: per-episode labels and partials
(round-tripped through JSON as between tasks), the reduction, then the per-episode pass.
"""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from fleetdata.pipeline.ingest.run import ingest_sources
from fleetdata.pipeline.labels.stage import label_episode
from fleetdata.pipeline.normalize import (
    N_CHANNELS,
    NormalizeConfig,
    ScaleError,
    compute_scales,
    horizon_reach_m,
    merge_partials,
    merge_stats,
    normalization_report,
    normalize_samples,
    partial_from_json,
    partial_to_json,
    read_normalization_json,
    scale_for,
    stats_partial,
    traj_extent_m,
    write_normalization_json,
    write_samples,
)
from fleetdata.schemas.registry import NormalizationDef, load_datasets, load_embodiments
from fleetdata.schemas.validate import validate_parquet
from tests.builds import sample_refs

DATASETS, EMBODIMENTS = load_datasets(), load_embodiments()


@pytest.fixture(scope="module")
def ingested(sample_dir: Path, tmp_path_factory) -> dict[str, Path]:
    """'all': every sample source; 'before': the same minus one fleet segment and the SACSoN bag."""
    refs = sample_refs(sample_dir)
    before = [r for r in refs if r.dataset != "sacson" and not r.source.endswith("seg0001")]
    assert len(before) == len(refs) - 2
    out = {}
    for name, subset in (("before", before), ("all", refs)):
        out[name] = tmp_path_factory.mktemp(f"norm_ingest_{name}")
        ingest_sources(subset, DATASETS, EMBODIMENTS, out[name], progress=False)
    return out


def _build(ingest: Path, out: Path, datasets=DATASETS, previous: dict | None = None, refreeze=()) -> dict:
    """The three steps; returns normalization.json's content plus each dataset's scale key."""
    episodes = pq.read_table(ingest / "episodes.parquet").to_pylist()
    labels = {
        e["episode_id"]: label_episode(e, pq.read_table(ingest / "timeline" / f"{e['episode_id']}.parquet"))
        for e in episodes
    }
    partials = [partial_from_json(json.loads(json.dumps(partial_to_json(r.partial)))) for r in labels.values()]
    merged = merge_stats(partials)
    scales = compute_scales(merged, datasets, previous=previous, refreeze=refreeze)
    report = write_normalization_json(out / "stats" / "normalization.json", merged, scales)
    report["scale_keys"] = {name: s.key() for name, s in scales.items()}
    for e in episodes:
        table = normalize_samples(labels[e["episode_id"]].samples, scale_for(scales, e["dataset"]))
        write_samples(table, out / "samples" / f"{e['episode_id']}.parquet")
    return report


def _episodes(ingest: Path) -> dict[str, dict]:
    return {e["episode_id"]: e for e in pq.read_table(ingest / "episodes.parquet").to_pylist()}


def test_adding_sources_changes_no_existing_split_or_sample_row(ingested, tmp_path: Path):
    first = _build(ingested["before"], tmp_path / "a")
    assert _build(ingested["before"], tmp_path / "a2") == first
    files = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    assert all((tmp_path / "a" / f).read_bytes() == (tmp_path / "a2" / f).read_bytes() for f in files), (
        "same inputs, same bytes"
    )
    previous = read_normalization_json(tmp_path / "a/stats/normalization.json")
    assert previous == {k: v for k, v in first.items() if k != "scale_keys"}
    again = _build(ingested["all"], tmp_path / "b", previous=previous)
    old, new = _episodes(ingested["before"]), _episodes(ingested["all"])
    assert set(old) < set(new)
    for ep_id, row in old.items():
        assert new[ep_id]["split"] == row["split"]
        a = (tmp_path / "a/samples" / f"{ep_id}.parquet").read_bytes()
        assert a == (tmp_path / "b/samples" / f"{ep_id}.parquet").read_bytes(), row["source"]
    fleet_a, fleet_b = first["datasets"]["fleet"]["scale"], again["datasets"]["fleet"]["scale"]
    assert fleet_b["frozen"] and fleet_b["scale_m"] == fleet_a["scale_m"] and fleet_b["scale_source"] == "data"
    assert fleet_b["computed_from"] == fleet_a["computed_from"] == first["datasets"]["fleet"]["inputs_sha256"]
    # The new fleet segment moves the data quantile: without the frozen scale old rows would change.
    assert fleet_b["data_scale_m"] != fleet_a["scale_m"]
    assert not again["datasets"]["sacson"]["scale"]["frozen"]
    assert again["key"] != first["key"] and again["n_episodes"] == len(new)
    assert again["scale_keys"]["fleet"] == first["scale_keys"]["fleet"], "no existing episode re-runs"

    # A frozen scale is only reused under the parameters that made it.
    fleet = DATASETS["fleet"]
    other_q = {**DATASETS, "fleet": replace(fleet, normalization=replace(fleet.normalization, quantile=0.9))}
    assert not _build(ingested["all"], tmp_path / "q", other_q, previous=again)["datasets"]["fleet"]["scale"]["frozen"]

    # Re-freezing is the deliberate way to move a scale: it rewrites that dataset's rows only.
    third = _build(ingested["all"], tmp_path / "c", previous=again, refreeze=("fleet",))
    assert third["datasets"]["fleet"]["scale"]["scale_m"] == fleet_b["data_scale_m"]
    assert third["scale_keys"]["fleet"] != again["scale_keys"]["fleet"]
    for ep_id, row in new.items():
        same = (tmp_path / "b/samples" / f"{ep_id}.parquet").read_bytes() == (
            tmp_path / "c/samples" / f"{ep_id}.parquet"
        ).read_bytes()
        assert same == (row["dataset"] != "fleet")


def test_samples_rows_are_normalised_validated_and_report_the_scale(ingested, tmp_path: Path):
    report = _build(ingested["all"], tmp_path)
    ep = next(iter(_episodes(ingested["all"]).values()))
    raw = label_episode(ep, pq.read_table(ingested["all"] / "timeline" / f"{ep['episode_id']}.parquet")).samples
    assert normalize_samples(raw.slice(0, 0), 1.0).num_rows == 0
    clipped: dict[str, list[bool]] = {}
    for ep_id, row in _episodes(ingested["all"]).items():
        path = tmp_path / "samples" / f"{ep_id}.parquet"
        assert validate_parquet(path, "samples") > 0
        t = pq.read_table(path)
        scale = report["datasets"][row["dataset"]]["scale"]["scale_m"]
        traj = t.column("traj_m").combine_chunks().flatten().to_numpy().reshape(-1, 20, 3).astype(np.float64)
        norm = t.column("traj_norm").combine_chunks().flatten().to_numpy().reshape(-1, 20, 3)
        assert np.allclose(norm[..., :2], np.clip(traj[..., :2] / scale, -1, 1), atol=1e-6)
        assert np.allclose(norm[..., 2], traj[..., 2] / np.pi, atol=1e-6)
        assert np.array_equal(t.column("clipped").to_numpy(), traj_extent_m(traj.reshape(-1, 60)) > scale)
        assert set(t.column("scale_m").to_pylist()) == {np.float32(scale)}
        clipped.setdefault(row["dataset"], []).extend(t.column("clipped").to_pylist())
    for name, d in report["datasets"].items():
        s = d["scale"]
        assert s["scale_source"] == "data" and s["scale_m"] == s["data_scale_m"]
        assert s["clip_rate"] == np.mean(clipped[name]) <= 1 - DATASETS[name].normalization.quantile
        assert d["stats"]["count"] == d["counts"]["targets"] > 0
        assert np.shape(d["stats"]["q99"]) == (20, 3)


def test_a_hand_set_scale_overrides_the_data_and_says_so(ingested, tmp_path: Path):
    text = Path("schemas/datasets.yaml").read_text()
    marker = "embodiment: fleet_delivery"
    head, tail = text.split(marker)
    tail = tail.replace("scale_m: null}", "scale_m: 2.5}", 1)
    (tmp_path / "datasets.yaml").write_text(head + marker + tail)
    datasets = load_datasets(tmp_path / "datasets.yaml")
    data = _build(ingested["all"], tmp_path / "data")
    # The config wins even over a frozen data scale from the previous build.
    config = _build(ingested["all"], tmp_path / "config", datasets, previous=data)
    on_disk = json.loads((tmp_path / "config/stats/normalization.json").read_text())
    assert on_disk == {k: v for k, v in config.items() if k != "scale_keys"}
    assert config["datasets"]["fleet"]["scale"]["scale_source"] == "config"
    assert config["datasets"]["fleet"]["scale"]["scale_m"] == 2.5
    assert config["datasets"]["fleet"]["scale"]["data_scale_m"] == data["datasets"]["fleet"]["scale"]["scale_m"]
    assert {d["scale"]["scale_source"] for n, d in config["datasets"].items() if n != "fleet"} == {"data"}
    assert config["key"] != data["key"]
    for ep_id, row in _episodes(ingested["all"]).items():
        scales = set(pq.read_table(tmp_path / "config/samples" / f"{ep_id}.parquet").column("scale_m").to_pylist())
        want = 2.5 if row["dataset"] == "fleet" else data["datasets"][row["dataset"]]["scale"]["scale_m"]
        assert scales == {np.float32(want)}


def _partials(episodes: list[tuple[int, np.ndarray]]):
    return [
        stats_partial(traj, f"ds{d}", d, [(f"ep{i:03d}", f"h{i}")], {"samples": len(traj)})
        for i, (d, traj) in enumerate(episodes)
    ]


def _exact(p) -> dict:
    """Everything that must merge exactly (not the float moments)."""
    d = partial_to_json(p)
    return {k: d[k] for k in ("dataset", "dataset_id", "inputs", "counts", "n", "min", "max", "hist", "extent")}


episode_st = st.tuples(
    st.integers(0, 1),
    st.integers(0, 12).flatmap(lambda m: arrays(np.float32, (m, N_CHANNELS), elements=st.floats(-8, 8, width=32))),
)


@settings(max_examples=100, deadline=None, derandomize=True)
@given(st.lists(episode_st, min_size=1, max_size=6), st.randoms(use_true_random=False))
def test_merging_in_any_order_or_grouping_equals_one_pass(episodes, rnd):
    partials = _partials(episodes)
    for d in {d for d, _ in episodes}:
        mine = [(i, t) for i, (dd, t) in enumerate(episodes) if dd == d]
        one = stats_partial(
            np.concatenate([t for _, t in mine]),
            f"ds{d}",
            d,
            [(f"ep{i:03d}", f"h{i}") for i, _ in mine],
            {"samples": sum(len(t) for _, t in mine)},
        )
        group = [partials[i] for i, _ in mine]
        rnd.shuffle(group)
        cut = sorted(rnd.sample(range(1, len(group)), rnd.randint(0, len(group) - 1))) if len(group) > 1 else []
        chunks = [group[a:b] for a, b in zip([0] + cut, cut + [len(group)])]
        merged = merge_partials([merge_partials(c) for c in chunks])
        assert _exact(merged) == _exact(one)
        assert np.allclose(merged.mean, one.mean, rtol=1e-9, atol=1e-9)
        assert np.allclose(merged.m2, one.m2, rtol=1e-9, atol=1e-7)
        # Quantiles are upper bin edges of the order statistic: within one bin of numpy's.
        values = np.concatenate([t for _, t in mine]).astype(np.float64)
        extent = traj_extent_m(values)
        for q in (0.01, 0.5, 0.95, 0.99):
            if len(values):
                rank = max(1, int(np.ceil(q * len(values)))) - 1
                for c, w in ((0, NormalizeConfig().xy_bin_m), (2, NormalizeConfig().yaw_bin_rad)):
                    exact = np.sort(values[:, c])[rank]
                    assert exact - 1e-12 <= merged.hist[c].quantile(q) < exact + w + 1e-12
                scale = merged.extent.quantile(q)
                assert np.sort(extent)[rank] - 1e-12 <= scale
                assert merged.extent.share_above(scale) == np.mean(extent > scale) <= 1 - q + 1e-12
    # The same set of partials in any order gives byte-identical reports.
    shuffled = list(partials)
    rnd.shuffle(shuffled)
    a, b = merge_stats(partials), merge_stats(shuffled)
    assert json.dumps(partial_to_json(a.overall)) == json.dumps(partial_to_json(b.overall))


def test_scale_problems_are_clear_errors():
    moving = np.tile(np.float32([1.0, 0.0, 0.0]), (5, 20))
    merged = merge_stats([stats_partial(np.zeros((5, N_CHANNELS), np.float32), "fleet", 0, [("a", "h")], {})])
    with pytest.raises(ScaleError, match="fleet"):
        compute_scales(merged, DATASETS)  # all stationary: a degenerate scale
    empty = merge_stats([stats_partial(np.zeros((0, N_CHANNELS), np.float32), "fleet", 0, [("a", "h")], {})])
    assert compute_scales(empty, DATASETS) == {}
    with pytest.raises(ScaleError, match="scale_m"):
        scale_for({}, "fleet")
    assert normalization_report(empty, {})["datasets"]["fleet"]["scale"] is None
    wrong_id = merge_stats([stats_partial(moving, "fleet", 7, [("a", "h")], {})])
    with pytest.raises(ScaleError, match="registry"):
        compute_scales(wrong_id, DATASETS)
    ok = merge_stats([stats_partial(moving, "fleet", 0, [("a", "h")], {})])
    scales = compute_scales(ok, DATASETS)
    assert scales["fleet"].scale_m == pytest.approx(1.0) and scales["fleet"].clip_rate == 0.0
    # Different histogram resolutions are different statistics: they never merge silently.
    coarse = stats_partial(moving, "fleet", 0, [("b", "h")], {}, NormalizeConfig(extent_bin_m=0.01))
    with pytest.raises(ValueError, match="parameters"):
        merge_partials([ok.overall, coarse])
    assert normalization_report(ok, scales)["datasets"]["fleet"]["scale"]["scale_source"] == "data"


def test_a_dataset_without_train_targets_is_scaled_by_its_embodiments_reach():
    """No train target to fit on (not even one episode): the scale comes from the registry alone,
    the embodiment's max speed over the 4 s horizon, unless the dataset configures one."""
    nothing = merge_stats([])
    assert nothing.overall is None and nothing.per_dataset == {}
    spot = EMBODIMENTS[DATASETS["scand_spot"].embodiment]
    reach = horizon_reach_m(spot.max_speed_mps)
    assert reach == pytest.approx(spot.max_speed_mps * 4.0)
    scales = compute_scales(nothing, DATASETS, reach_m={"scand_spot": reach})
    s = scales["scand_spot"]
    assert (s.scale_m, s.scale_source, s.frozen, s.data_scale_m) == (reach, "embodiment_reach", False, None)
    configured = {**DATASETS, "scand_spot": replace(DATASETS["scand_spot"], normalization=NormalizationDef(0.95, 3.0))}
    assert compute_scales(nothing, configured, reach_m={"scand_spot": reach})["scand_spot"].scale_source == "config"
    report = normalization_report(nothing, scales)
    assert report["overall"] is None and report["n_episodes"] == 0 and report["fitted_on"] == ["train"]
    assert report["datasets"]["scand_spot"]["stats"] is None
