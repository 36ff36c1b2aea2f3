"""Open-loop evaluation of a real small build: the nearest-anchor oracle against the anchors' fit
error recomputed here by brute force, every reference predictor's report, predictions files
(round trip to identical metrics, and what a broken one is told)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from fleetdata.dags import graph
from fleetdata.evaluation import run
from fleetdata.evaluation.predictions import PredictionsError, read_predictions, write_predictions
from fleetdata.evaluation.predictors import PREDICTORS
from fleetdata.evaluation.run import evaluate_build, render_table
from fleetdata.evaluation.samples import read_split
from fleetdata.schemas.registry import packaged_registry

# Seed 8 puts the session sample data's scand_jackal and scand_spot episodes in eval and the two fleet
# episodes and sacson in train (val and test empty): two datasets and embodiments to group by.
SPLIT = {"seed": 8, "val": 0.0, "test": 0.0, "eval": 0.4}
METRICS = {"minADE", "minFDE", "L2", "minMOE", "mAP", "miss_rate", "n"}
DATASET = {d.id: d.name for d in packaged_registry().datasets.values()}
EMBODIMENT = {d.name: d.embodiment for d in packaged_registry().datasets.values()}


@pytest.fixture(scope="module")
def build(tiny_build) -> Path:
    # The samples and anchors need no frames: a product without the video stage builds in seconds.
    stages = tuple(
        s
        for s in graph.PRODUCTS["pretrain"].stages[: graph.PRODUCTS["pretrain"].stages.index("anchors") + 1]
        if s not in ("video", "report_parts")
    )
    with pytest.MonkeyPatch.context() as mp:
        mp.setitem(graph.PRODUCTS, "pretrain", graph.Product("pretrain", stages, None))
        _, out, report = tiny_build("eval-test", params={"split": SPLIT}, workers=1, processes=False)
    assert not report.failed
    return out


def _eval_rows(build: Path) -> list[dict]:
    """The eval split's samples read with pyarrow alone (not through fleetdata.evaluation)."""
    episodes = pq.read_table(build / "episodes.parquet").to_pylist()
    rows = []
    for e in episodes:
        path = build / "samples" / f"{e['episode_id']}.parquet"
        if e["split"] == "eval" and path.exists():
            rows += pq.read_table(path).to_pylist()
    return rows


def test_the_oracles_min_ade_is_the_anchors_fit_error_on_eval(build: Path):
    rows = _eval_rows(build)
    assert len({r["dataset_id"] for r in rows}) == 2, "the split seed no longer gives two eval datasets"
    anchors = np.load(build / "anchors" / "anchors.npy")  # (K, 20, 3) normalised
    dims = 3 if json.loads((build / "anchors" / "anchors.json").read_text())["dims"] == "xy_theta" else 2
    ades, ids = [], []
    for r in rows:
        norm = np.array(r["traj_norm"], np.float64).reshape(20, 3)
        metres = np.array(r["traj_m"], np.float64).reshape(20, 3)
        # The assignment metric: squared distance over the normalised xy (xyθ) of every waypoint.
        k = int(np.argmin([((norm[:, :dims] - a[:, :dims]) ** 2).sum() for a in anchors]))
        anchor_xy_m = anchors[k, :, :2] * r["scale_m"]
        ades.append(np.mean([np.hypot(*(anchor_xy_m[j] - metres[j, :2])) for j in range(20)]))
        ids.append(k)
    report = evaluate_build(build, predictor="nearest_anchor")
    assert report["n_samples"] == len(rows)
    # float32 candidates (the predictions file's precision): equal to ~1e-7 m.
    assert report["overall"]["minADE"] == pytest.approx(np.mean(ades), abs=1e-6)
    # The same anchors the anchor stage assigned these samples.
    assignment = pq.read_table(build / "anchors" / "assignment.parquet").to_pylist()
    stage = {(a["episode_id"], a["tick"]): a["anchor_id"] for a in assignment}
    assert [stage[(r["episode_id"], r["tick"])] for r in rows] == ids


@pytest.mark.parametrize("predictor, k", [("constant_velocity", 1), ("nearest_anchor", 1), ("anchor_prior", 64)])
def test_each_reference_predictor_reports_every_metric_per_group(build: Path, predictor: str, k: int):
    rows = _eval_rows(build)
    report = evaluate_build(build, predictor=predictor)
    assert report["split"] == "eval" and report["predictor"] == predictor and report["K"] == k
    datasets = sorted({DATASET[r["dataset_id"]] for r in rows})
    assert sorted(report["by_dataset"]) == datasets
    assert sorted(report["by_embodiment"]) == sorted({EMBODIMENT[d] for d in datasets})
    for group in [report["overall"], *report["by_dataset"].values(), *report["by_embodiment"].values()]:
        assert METRICS <= set(group)
        assert all(np.isfinite(group[m]) for m in METRICS - {"minMOE"})
        assert 0 <= group["mAP"] <= 1 and 0 <= group["miss_rate"] <= 1
    assert sum(g["n"] for g in report["by_dataset"].values()) == report["overall"]["n"] == len(rows)
    assert set(report["definitions"]) == METRICS - {"n"}
    table = render_table(report)
    assert "overall" in table and all(f"dataset {d}" in table for d in datasets)
    json.dumps(report)  # JSON-ready


def test_the_anchor_prior_scores_anchors_by_train_frequency(build: Path):
    samples = read_split(build, "eval")
    pred = PREDICTORS["anchor_prior"](build)(samples)
    assignment = pq.read_table(build / "anchors" / "assignment.parquet").to_pylist()
    train = {e["episode_id"] for e in pq.read_table(build / "episodes.parquet").to_pylist() if e["split"] == "train"}
    counts = np.bincount([a["anchor_id"] for a in assignment if a["episode_id"] in train], minlength=64)
    np.testing.assert_allclose(pred.scores[0], counts / counts.sum())
    assert (pred.scores == pred.scores[0]).all()
    # The prior's minADE over all 64 anchors cannot exceed the one-anchor oracle's.
    prior = evaluate_build(build, predictor="anchor_prior")["overall"]
    oracle = evaluate_build(build, predictor="nearest_anchor")["overall"]
    assert prior["minADE"] <= oracle["minADE"] + 1e-9


@pytest.mark.parametrize("predictor", sorted(PREDICTORS))
def test_a_predictor_written_to_a_file_scores_the_same(build: Path, tmp_path: Path, predictor: str):
    samples = read_split(build, "eval")
    pred = PREDICTORS[predictor](build)(samples)
    path = tmp_path / "predictions.parquet"
    write_predictions(path, samples.keys, pred.candidates, pred.scores)
    from_file = evaluate_build(build, predictions=path)
    direct = evaluate_build(build, predictor=predictor)
    assert from_file["predictions"] == str(path) and from_file["predictor"] is None
    for key in ("overall", "by_dataset", "by_embodiment", "K", "n_samples"):
        assert from_file[key] == direct[key]


def test_blocks_do_not_change_the_numbers(build: Path, tmp_path: Path, monkeypatch):
    samples = read_split(build, "eval")
    pred = PREDICTORS["anchor_prior"](build)(samples)
    path = tmp_path / "prior.parquet"
    write_predictions(path, samples.keys, pred.candidates, pred.scores)
    whole = [evaluate_build(build, predictor="anchor_prior"), evaluate_build(build, predictions=path)]
    assert len(samples) < run.BLOCK_SAMPLES  # one block above; 100-sample blocks (and a short last one) below
    monkeypatch.setattr(run, "BLOCK_SAMPLES", 100)
    assert [evaluate_build(build, predictor="anchor_prior"), evaluate_build(build, predictions=path)] == whole


def test_missing_predictions_name_how_many_and_one_key(build: Path, tmp_path: Path):
    samples = read_split(build, "eval")
    pred = PREDICTORS["constant_velocity"](build)(samples)
    path = tmp_path / "partial.parquet"
    write_predictions(path, samples.keys[3:], pred.candidates[3:], pred.scores[3:])
    with pytest.raises(
        PredictionsError, match=rf"3 of {len(samples)} samples have no prediction \(e\.g\. '{samples.keys[0]}'\)"
    ):
        evaluate_build(build, predictions=path)


def test_evaluate_build_refuses_bad_arguments(build: Path, tmp_path: Path):
    with pytest.raises(ValueError, match="exactly one"):
        evaluate_build(build)
    with pytest.raises(ValueError, match="exactly one"):
        evaluate_build(build, predictor="constant_velocity", predictions=tmp_path / "p.parquet")
    with pytest.raises(ValueError, match="unknown predictor 'magic'"):
        evaluate_build(build, predictor="magic")
    with pytest.raises(ValueError, match="no samples in split 'test'"):
        evaluate_build(build, predictor="constant_velocity", split="test")


def _write(path: Path, keys: list[str], candidates: list[list[float]], scores: list[list[float]]) -> Path:
    pq.write_table(pa.table({"sample_key": keys, "candidates": candidates, "scores": scores}), path)
    return path


def test_broken_predictions_files_are_refused(tmp_path: Path):
    one = [0.0] * 60
    with pytest.raises(PredictionsError, match="same K"):
        read_predictions(
            _write(tmp_path / "k.parquet", ["a_000001", "a_000002"], [one, one * 2], [[1.0], [1.0, 2.0]]), []
        )
    with pytest.raises(PredictionsError, match="120 values per row"):
        read_predictions(_write(tmp_path / "n.parquet", ["a_000001"], [one], [[1.0, 2.0]]), [])
    with pytest.raises(PredictionsError, match="more than once"):
        read_predictions(_write(tmp_path / "d.parquet", ["a_000001", "a_000001"], [one, one], [[1.0], [1.0]]), [])
    with pytest.raises(PredictionsError, match="finite"):
        read_predictions(_write(tmp_path / "f.parquet", ["a_000001"], [one], [[float("nan")]]), ["a_000001"])
    with pytest.raises(PredictionsError, match="not a predictions file"):
        read_predictions(_write(tmp_path / "c.parquet", ["a_000001"], [one], [[1.0]]).with_name("nope.parquet"), [])
    pq.write_table(pa.table({"sample_key": ["a_000001"]}), tmp_path / "cols.parquet")
    with pytest.raises(PredictionsError, match="not a predictions file"):
        read_predictions(tmp_path / "cols.parquet", [])
    # Rows of other samples are ignored; the asked ones come back in the asked order.
    ramp = [float(i) for i in range(60)]
    path = _write(
        tmp_path / "ok.parquet", ["b_000002", "x_000009", "b_000001"], [ramp, one, one], [[2.0], [0.0], [1.0]]
    )
    candidates, scores = read_predictions(path, ["b_000001", "b_000002"]).block(0, 2)
    assert candidates.shape == (2, 1, 20, 3) and scores.tolist() == [[1.0], [2.0]]
    assert candidates[1, 0, 19, 2] == 59.0


def test_the_truth_as_predictions_scores_perfectly(build: Path, tmp_path: Path):
    """Every metric's best value for the eval samples' own traj_m as the one candidate."""
    samples = read_split(build, "eval")
    path = tmp_path / "truth.parquet"
    write_predictions(path, samples.keys, samples.traj_m[:, None], np.ones((len(samples), 1)))
    report = evaluate_build(build, predictions=path)
    for group in (report["overall"], *report["by_dataset"].values(), *report["by_embodiment"].values()):
        assert [group[m] for m in ("minADE", "minFDE", "L2", "minMOE", "miss_rate")] == [0.0] * 5, group
        assert group["mAP"] == 1.0 and group["n_moe"] > 0
    assert report["note"] is None


def test_the_oracle_says_why_it_can_score_below_constant_velocity(build: Path):
    report = evaluate_build(build, "nearest_anchor")
    assert "below constant_velocity" in report["note"]
    assert render_table(report).splitlines()[-1] == f"note: {report['note']}"
    assert evaluate_build(build, "constant_velocity")["note"] is None


def test_the_cli_prints_the_metrics_as_json_and_as_a_table(build: Path, capsys):
    from fleetdata.cli import main

    assert main(["eval", str(build), "--predictor", "constant_velocity", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report == json.loads(json.dumps(evaluate_build(build, "constant_velocity")))
    assert main(["eval", str(build), "--predictor", "anchor_prior"]) == 0
    table = capsys.readouterr().out
    assert "minADE" in table and "mAP" in table and "overall" in table
    assert main(["eval", str(build), "--predictor", "no_such_predictor"]) == 1
    assert "unknown predictor" in capsys.readouterr().err


def test_no_fitted_quantity_sees_an_eval_sample(build: Path):
    """The scales' statistics and the anchors cover the train episodes exactly, as the manifest says;
    a dataset with no train episode is scaled by its embodiment's horizon reach (no data)."""
    episodes = pq.read_table(build / "episodes.parquet").to_pylist()
    train = {e["episode_id"] for e in episodes if e["split"] == "train"}
    samples = {ep: pq.read_metadata(build / "samples" / f"{ep}.parquet").num_rows for ep in train}
    fitted = json.loads((build / "manifest.json").read_text())["fitted"]
    assert set(fitted) == {"normalize", "anchors"}
    for stage in fitted.values():
        assert stage["splits"] == ["train"]
        assert (stage["episodes"], stage["samples"]) == (len(train), sum(samples.values()))
    norm = json.loads((build / "stats/normalization.json").read_text())
    assert norm["fitted_on"] == ["train"] and norm["n_episodes"] == len(train)
    train_datasets = {e["dataset"] for e in episodes if e["split"] == "train"}
    for name, d in norm["datasets"].items():
        untrained = d["scale"]["scale_source"] == "embodiment_reach"
        assert untrained == (name not in train_datasets)
        assert untrained == (d["stats"] is None)
        assert d["n_episodes"] == sum(e["dataset"] == name for e in episodes if e["episode_id"] in train)
    anchors = json.loads((build / "anchors/anchors.json").read_text())
    assert anchors["fitted_on"] == {k: fitted["anchors"][k] for k in ("splits", "episodes", "samples")}
    assert anchors["metrics_by_split"]["eval"]["n_samples"] == len(_eval_rows(build))
