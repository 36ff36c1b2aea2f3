"""The dataset report: its numbers against an independent recomputation from the tables (pyarrow and
numpy, no polars), missing inputs, determinism, and the page rendered in headless Chromium."""

from __future__ import annotations

import csv
import html
import json
import re
import shutil
import subprocess
from collections import Counter, defaultdict
from pathlib import Path

import cv2
import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from fleetdata.pipeline.report.deployment import deployment_metrics
from fleetdata.pipeline.report.gallery import TOP_VIEW_PX, context_strip, load_views, sample_tile, top_view
from fleetdata.pipeline.report.partials import context_thumbnail
from fleetdata.pipeline.report.stage import absence_reason, build_report
from fleetdata.schemas.registry import load_datasets, load_embodiments
from fleetdata.schemas.tables import CONTEXT_TICKS, FRAMES, INTERVENTIONS, PREFERENCE_PAIRS, QUARANTINE, TICK_HZ
from tests.builds import source
from tests.faults import truncate

DATASET = {d.id: d.name for d in load_datasets().values()}
EMBODIMENT = {e.id: e.name for e in load_embodiments().values()}
K = 64


# --- fixtures: a real build (with a broken log), with and without frames, anchors and preferences ---


def _add_frames(root: Path) -> None:
    """FRAMES tables: a 352x128 JPEG for every 5th tick that has a source frame."""
    for tl_path in sorted((root / "timeline").glob("*.parquet")):
        tl = pq.read_table(tl_path, columns=["tick", "t_ns", "frame_index", "frame_offset_ns"]).to_pylist()
        rows = []
        for r in tl:
            if r["frame_index"] < 0 or r["tick"] % 5:
                continue
            img = np.full((128, 352, 3), (40 + r["tick"] % 200, 120, 200), np.uint8)
            cv2.putText(
                img, f"{tl_path.stem[:6]} {r['tick']}", (10, 70), cv2.FONT_HERSHEY_SIMPLEX, 1.0, (255, 255, 255)
            )
            rows.append(
                {
                    "episode_id": tl_path.stem,
                    "tick": r["tick"],
                    "t_ns": r["t_ns"],
                    "frame_offset_ns": r["frame_offset_ns"],
                    "jpeg": cv2.imencode(".jpg", img)[1].tobytes(),
                    "width": 352,
                    "height": 128,
                    "view_id": "view-test",
                }
            )
        (root / "frames").mkdir(exist_ok=True)
        pq.write_table(pa.Table.from_pylist(rows, schema=FRAMES), root / "frames" / tl_path.name)


def _samples(root: Path, columns: list[str]) -> dict[str, dict[str, np.ndarray]]:
    """Per episode id, the named samples columns as numpy (fixed-size lists as 2-D arrays)."""
    out = {}
    for f in sorted((root / "samples").glob("*.parquet")):
        t = pq.read_table(f, columns=columns)
        out[f.stem] = {
            c: (
                t.column(c).combine_chunks().flatten().to_numpy().reshape(t.num_rows, -1)
                if pa.types.is_fixed_size_list(t.schema.field(c).type)
                else t.column(c).to_numpy()
            )
            for c in columns
        }
    return out


def _add_anchors(root: Path) -> None:
    """K anchors taken from evenly spaced samples' traj_norm; every sample assigned to its nearest."""
    shutil.rmtree(root / "anchors", ignore_errors=True)
    s = _samples(root, ["tick", "traj_norm"])
    ids = np.concatenate([np.full(len(v["tick"]), e) for e, v in s.items()])
    ticks = np.concatenate([v["tick"] for v in s.values()])
    x = np.concatenate([v["traj_norm"] for v in s.values()]).astype(np.float64)
    anchors = x[np.linspace(0, len(x) - 1, K).astype(int)]
    nearest = ((x[:, None, :] - anchors[None]) ** 2).sum(-1).argmin(1)
    (root / "anchors").mkdir()
    np.save(root / "anchors/anchors.npy", anchors.reshape(K, 20, 3).astype(np.float32))
    (root / "anchors/anchors.json").write_text(json.dumps({"k": K, "method": "test", "inertia": 1.5}))
    pq.write_table(
        pa.table({"episode_id": ids, "tick": pa.array(ticks, pa.int32()), "anchor_id": pa.array(nearest, pa.int16())}),
        root / "anchors/assignment.parquet",
    )


_JPEG = cv2.imencode(".jpg", np.full((128, 352, 3), 90, np.uint8))[1].tobytes()


def _add_preferences(root: Path) -> None:
    """The preferences stage's layout: per log pairs/, interventions/ (one takeover per episode
    with control mode and one open at the log's start), quarantine/ (empty) and summary/."""
    eps = [e for e in pq.read_table(root / "episodes.parquet").to_pylist() if e["has_control_mode"]]
    for i, e in enumerate(eps):
        key = f"log{i:02d}"
        pairs = [
            {
                "pair_id": f"{e['episode_id']}_0_{j}",
                "episode_id": e["episode_id"],
                "tick": 100 + j,
                "t_ns": 0,
                "intervention_index": 0,
                "robot_instance": e["robot_instance"],
                "dataset_id": e["dataset_id"],
                "embodiment_id": e["embodiment_id"],
                "x_plus_m": [0.0] * 60,
                "x_plus_valid": [True] * 20,
                "x_minus_m": [0.1] * 60,
                "h_plus": j,
                "h_minus": 1,
                "plan_age_ns": 100_000_000 * (j + 1),
                "context_frames": [_JPEG] * 11,  # the gallery draws pairs on their newest context frame
            }
            for j in range(3)
        ]
        common = {
            "source": e["source"],
            "dataset_id": e["dataset_id"],
            "embodiment_id": e["embodiment_id"],
            "robot_instance": e["robot_instance"],
            "start_err_ns": 0,
            "end_err_ns": 0,
            "open_end": False,
            "plan_stamp_ns": None,
        }
        interventions = [
            {
                **common,
                "log_index": 0,
                "episode_id": None,
                "intervention_index": None,
                "start_ns": 0,
                "end_ns": 1_000_000_000,
                "duration_s": 1.0,
                "open_start": True,
                "n_pairs": 0,
            },
            {
                **common,
                "log_index": 1,
                "episode_id": e["episode_id"],
                "intervention_index": 0,
                "start_ns": 5_000_000_000,
                "end_ns": 7_500_000_000 + i * 1_000_000_000,
                "duration_s": 2.5 + i,
                "open_start": False,
                "n_pairs": 3,
            },
        ]
        tables = {
            "pairs": (pairs, PREFERENCE_PAIRS),
            "interventions": (interventions, INTERVENTIONS),
            "quarantine": ([], QUARANTINE),
        }
        for folder, (rows, schema) in tables.items():
            (root / "preferences" / folder).mkdir(parents=True, exist_ok=True)
            pq.write_table(pa.Table.from_pylist(rows, schema=schema), root / "preferences" / folder / f"{key}.parquet")
        (root / "preferences/summary").mkdir(exist_ok=True)
        (root / f"preferences/summary/{key}.json").write_text(
            json.dumps({"interventions": 2, "pairs": 3, "skipped": {"open_start": 1, "similar": i}})
        )


LATER_STAGES = ("frames", "anchors", "preferences")  # folders other stages are adding to builds


@pytest.fixture(scope="module")
def builds(sample_dir: Path, tmp_path_factory, tiny_build) -> tuple[Path, Path]:
    """(bare: a real build without frames/, anchors/ and preferences/; full: the real build with
    each of them, synthesised where the pipeline does not make it yet; preferences/ always
    synthetic, since the tests check its exact contents)."""
    tmp = tmp_path_factory.mktemp("report")
    extra = tmp / "extra"
    (extra / "scand").mkdir(parents=True)
    truncate(sample_dir / "scand/jackal_000.bag", extra / "scand/jackal_666.bag", 0.6)  # -> quarantine
    shutil.copytree(sample_dir / "calibration", extra / "calibration")
    full = tmp / "full"
    # threads, not processes: a small build does not pay for starting worker processes
    extra_sources = [source("scand_jackal", extra)]
    assert not tiny_build("report-test", out=full, extra_sources=extra_sources, processes=False).report.failed
    bare = tmp / "bare"
    shutil.copytree(full, bare, ignore=lambda folder, names: LATER_STAGES if Path(folder) == full else ())
    if not (full / "frames").is_dir():
        _add_frames(full)
    if not (full / "anchors/anchors.npy").is_file():
        _add_anchors(full)
    shutil.rmtree(full / "preferences", ignore_errors=True)
    _add_preferences(full)
    return bare, full


@pytest.fixture(scope="module")
def bare_report(builds) -> dict:
    return build_report(builds[0])


@pytest.fixture(scope="module")
def full_report(builds) -> dict:
    return build_report(builds[1])


def _csv(path: Path) -> list[dict]:
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _episodes(root: Path) -> list[dict]:
    return pq.read_table(root / "episodes.parquet").to_pylist()


def _rows_per_episode(root: Path, folder: str) -> dict[str, int]:
    return {f.stem: pq.read_metadata(f).num_rows for f in sorted((root / folder).glob("*.parquet"))}


# --- the numbers -------------------------------------------------------------------------------


def test_volume_equals_the_tables(builds, full_report):
    root = builds[1]
    frames, samples = _rows_per_episode(root, "frames"), _rows_per_episode(root, "samples")
    groupings = {
        "dataset": lambda e: DATASET[e["dataset_id"]],
        "embodiment": lambda e: EMBODIMENT[e["embodiment_id"]],
        "robot_instance": lambda e: e["robot_instance"],
        "split": lambda e: e["split"],
    }
    for key, of in groupings.items():
        expected = defaultdict(lambda: Counter())
        for e in _episodes(root):
            g = expected[of(e)]
            g["episodes"] += 1
            g["seconds"] += e["duration_s"]
            g["ticks"] += e["n_ticks"]
            g["frames"] += frames.get(e["episode_id"], 0)
            g["samples"] += samples.get(e["episode_id"], 0)
        got = {r[key]: r for r in full_report["sections"]["volume"][f"by_{key}"]}
        assert set(got) == set(expected)
        for name, g in expected.items():
            r = got[name]
            assert (r["episodes"], r["ticks"], r["frames"], r["samples"]) == (
                g["episodes"],
                g["ticks"],
                g["frames"],
                g["samples"],
            )
            assert r["hours"] == pytest.approx(g["seconds"] / 3600, rel=1e-12)
        on_disk = {r[key]: r for r in _csv(root / f"report/volume-by_{key}.csv")}
        assert {n: int(r["samples"]) for n, r in on_disk.items()} == {n: g["samples"] for n, g in expected.items()}
    total = full_report["sections"]["volume"]["total"]
    assert total["frames"] == sum(frames.values()) and total["samples"] == sum(samples.values())


def _motion_values(root: Path) -> dict[str, dict[str, np.ndarray]]:
    """Per quantity and dataset name, the values the report histograms, recomputed with numpy."""
    ds = {e["episode_id"]: DATASET[e["dataset_id"]] for e in _episodes(root)}
    out: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for f in sorted((root / "timeline").glob("*.parquet")):
        t = pq.read_table(f, columns=["v_mps", "w_radps", "valid"])
        valid = t.column("valid").to_numpy(zero_copy_only=False)
        out["speed_mps"][ds[f.stem]].append(t.column("v_mps").to_numpy().astype(np.float64)[valid])
        out["yaw_rate_radps"][ds[f.stem]].append(t.column("w_radps").to_numpy().astype(np.float64)[valid])
    for ep, s in _samples(root, ["traj_m"]).items():
        traj = s["traj_m"].astype(np.float64).reshape(-1, 20, 3)
        length, px, py = None, 0.0, 0.0
        for i in range(20):  # waypoint by waypoint, like the report
            x, y = traj[:, i, 0], traj[:, i, 1]
            seg = np.sqrt((x - px) * (x - px) + (y - py) * (y - py))
            length = seg if length is None else length + seg
            px, py = x, y
        out["path_length_4s_m"][ds[ep]].append(length)
        moving = length >= 0.5
        out["curvature_radpm"][ds[ep]].append(traj[moving, 19, 2] / length[moving])
    return {q: {d: np.concatenate(v) for d, v in per.items()} for q, per in out.items()}


def test_motion_histograms_and_stats_equal_numpy(builds, full_report):
    root = builds[1]
    values = _motion_values(root)
    bins = full_report["sections"]["motion"]["bins"]
    stats = {(r["dataset"], r["quantity"]): r for r in full_report["sections"]["motion"]["stats"]}
    for quantity, per_dataset in values.items():
        b = bins[quantity]
        rows = _csv(root / f"report/motion-hist_{quantity}.csv")
        for dataset, v in per_dataset.items():
            idx = np.clip(np.floor((v - b["lo"]) / b["width"]), 0, b["n"] - 1).astype(int)
            expected = np.bincount(idx, minlength=b["n"])
            got = [int(r["count"]) for r in rows if r["dataset"] == dataset]
            assert got == expected.tolist(), (quantity, dataset)
            s = stats[(dataset, quantity)]
            assert s["n"] == len(v) and s["min"] == v.min() and s["max"] == v.max()
            # the report's means are of sums of values in whole micro-units (report partials): within 5e-7
            assert s["mean"] == pytest.approx(v.mean(), rel=0, abs=5e-7)


def test_sync_section_equals_the_timelines_and_samples(builds, full_report):
    """Frame-offset quantiles (element floor(q·(n-1)) of the sorted values) within the report's
    stated bound (half a sketch bin: its partials keep fine fixed bins, not the values) and GPS-goal
    shares equal to numpy over the tables; the 20 Hz fleet camera's ticks sit on its frames."""
    root = builds[1]
    section = full_report["sections"]["sync"]
    ds = {e["episode_id"]: DATASET[e["dataset_id"]] for e in _episodes(root)}
    offsets, gps, rms = defaultdict(list), defaultdict(list), defaultdict(list)
    for f in sorted((root / "timeline").glob("*.parquet")):
        tl = pq.read_table(f, columns=["frame_index", "frame_offset_ns"])
        held = tl["frame_index"].to_numpy() >= 0
        offsets[ds[f.stem]].append(np.abs(tl["frame_offset_ns"].to_numpy()[held]) / 1e6)
    for f in sorted((root / "samples").glob("*.parquet")):
        s = pq.read_table(f, columns=["goal_source", "goal_fit_rms_m"])
        gps[ds[f.stem]].append(np.array(s["goal_source"].to_pylist()) == "gps")
        rms[ds[f.stem]].append(s["goal_fit_rms_m"].to_numpy(zero_copy_only=False))
    for row in section["frame_offset_ms"]:
        v = np.sort(np.concatenate(offsets[row["dataset"]]))
        assert row["n"] == len(v) and row["max"] == pytest.approx(v.max(), rel=1e-12)
        bound = section["quantile_error_bound"]["frame_offset_ms"]
        assert bound == 0.005
        assert abs(row["p50"] - v[(len(v) - 1) // 2]) <= bound + 1e-9
        assert abs(row["p90"] - v[int(np.floor(0.9 * (len(v) - 1)))]) <= bound + 1e-9
    assert {r["dataset"]: r["p50"] for r in section["frame_offset_ms"]}["fleet"] <= 2.0
    for row in section["goals"]:
        g = np.concatenate(gps[row["dataset"]])
        assert (row["samples"], row["gps_goals"]) == (len(g), int(g.sum()))
    fleet = {r["dataset"]: r for r in section["goals"]}["fleet"]
    assert fleet["gps_goal_share"] > 0.4
    fits = {r["dataset"]: r for r in section["goal_fit_rms_m"]}
    v = np.concatenate(rms["fleet"])
    assert fits["fleet"]["n"] == np.isfinite(v).sum() == fleet["gps_goals"]


def test_behaviour_and_normalisation_equal_the_tables(builds, full_report):
    root = builds[1]
    ds = {e["episode_id"]: DATASET[e["dataset_id"]] for e in _episodes(root)}
    flags = ["stationary", "reversing", "near_intervention", "clipped"]
    per: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for ep, s in _samples(root, flags).items():
        for f in flags:
            per[ds[ep]][f].append(s[f])
    got = {r["dataset"]: r for r in full_report["sections"]["motion"]["behaviour"]}
    for dataset, fl in per.items():
        for f in flags:
            assert got[dataset][f"{f}_share"] == pytest.approx(np.concatenate(fl[f]).mean(), rel=1e-12)
    norm = json.loads((root / "stats/normalization.json").read_text())["datasets"]
    table = {r["dataset"]: r for r in full_report["sections"]["normalisation"]["datasets"]}
    assert set(table) == set(norm)
    for name, d in norm.items():
        assert table[name]["scale_m"] == d["scale"]["scale_m"]
        assert table[name]["clip_rate"] == d["scale"]["clip_rate"]
        # a dataset without train episodes has no statistics: it is scaled by its embodiment's reach
        want = d["stats"]["extent_m"]["q95"] if d["stats"] else None
        assert table[name]["extent_q95_m"] == want
        assert (d["stats"] is None) == (d["scale"]["scale_source"] == "embodiment_reach")
        assert table[name]["clipped_sample_share"] == pytest.approx(got[name]["clipped_share"], rel=1e-12)


def test_fan_samples_are_real_samples(builds, full_report):
    root = builds[1]
    s = _samples(root, ["tick", "traj_m"])
    rows = _csv(root / "report/trajectories-fan_samples.csv")
    drawn = Counter()
    for r in rows:
        ep = s[r["episode_id"]]
        i = int(np.flatnonzero(ep["tick"] == int(r["tick"]))[0])
        w = int(r["waypoint"]) - 1
        assert np.float32(r["x_m"]) == ep["traj_m"][i, 3 * w] and np.float32(r["y_m"]) == ep["traj_m"][i, 3 * w + 1]
        drawn[r["dataset"]] += 1
    assert {d: n // 20 for d, n in drawn.items()} == full_report["sections"]["trajectories"]["samples_drawn"]
    assert all(100 <= n <= 150 for n in full_report["sections"]["trajectories"]["samples_drawn"].values())


def test_quarantine_equals_the_table(builds, full_report):
    rows = pq.read_table(builds[1] / "quarantine.parquet").to_pylist()
    assert rows, "the truncated bag is quarantined"
    section = full_report["sections"]["quarantine"]
    assert section["rows"] == len(rows)
    by_reason = Counter((r["stage"], r["reason"]) for r in rows)
    assert {(r["stage"], r["reason"]): r["rows"] for r in section["by_reason"]} == by_reason
    by_source = Counter((r["source"], r["stage"], r["reason"]) for r in rows)
    assert {(r["source"], r["stage"], r["reason"]): r["rows"] for r in section["by_source"]} == by_source
    assert any(r["reason"] == "unreadable" and "jackal_666" in r["source"] for r in rows)


def _manual_runs(mode: np.ndarray) -> list[tuple[int, int]]:
    manual = np.concatenate([[False], mode == 1, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(manual))
    return list(zip(edges[::2].tolist(), (edges[1::2] - 1).tolist()))


def test_interventions_equal_manual_runs_in_the_timelines(builds, full_report):
    root = builds[1]
    section = full_report["sections"]["interventions"]
    eps = {e["episode_id"]: e for e in _episodes(root)}
    expected, spans = Counter(), []
    for f in sorted((root / "timeline").glob("*.parquet")):
        for start, end in _manual_runs(pq.read_table(f, columns=["control_mode"]).column("control_mode").to_numpy()):
            long_enough = end - start + 1 >= np.ceil(section["min_takeover_s"] * TICK_HZ)
            kind = "manual_at_start" if start == 0 else "takeover" if long_enough else "glitch"
            spans.append((f.stem, start, end, kind))
            expected[(eps[f.stem]["robot_instance"], kind)] += 1
    got = [
        (r["episode_id"], int(r["start_tick"]), int(r["end_tick"]), r["kind"])
        for r in _csv(root / "report/interventions-spans.csv")
    ]
    assert got == spans
    assert section["interventions"] == sum(1 for s in spans if s[3] == "takeover") > 0
    for r in section["by_robot"]:
        assert r["interventions"] == expected[(r["robot_instance"], "takeover")]
        assert r["glitches"] == expected[(r["robot_instance"], "glitch")]
        logged = [e for e in eps.values() if e["robot_instance"] == r["robot_instance"] and e["has_control_mode"]]
        assert r["hours"] == pytest.approx(sum(e["duration_s"] for e in logged) / 3600, rel=1e-12)
    # The IR / NIR tables are deployment_metrics' rows (what `fleetdata interventions` prints).
    metrics = deployment_metrics(root, section["min_takeover_s"])
    assert {k: section["deployment"][k] for k in ("overall", "by_robot", "by_day")} == {
        k: metrics[k] for k in ("overall", "by_robot", "by_day")
    }
    assert metrics["overall"]["interventions"] == section["interventions"] and metrics["overall"]["IR"] > 0
    ir_rows = _csv(root / "report/interventions-ir_by_robot.csv")
    assert [r["robot_instance"] for r in ir_rows] == [r["robot_instance"] for r in metrics["by_robot"]]
    # The preferences stage's tables: logged interventions (not the open one) and skipped candidates.
    logs = sum(e["has_control_mode"] for e in eps.values())
    prefs = {t["table"]: (t["files"], t["rows"]) for t in section["preferences"]["tables"]}
    assert prefs == {"interventions": (logs, 2 * logs), "preference_pairs": (logs, 3 * logs), "quarantine": (logs, 0)}
    logged = [
        r
        for f in sorted((root / "preferences/interventions").glob("*.parquet"))
        for r in pq.read_table(f).to_pylist()
        if not r["open_start"]
    ]
    assert section["logged"] == len(logged) and section["plotted"] == "logged interventions"
    by_robot = {r["robot_instance"]: r for r in section["by_robot"]}
    for robot, n in Counter(r["robot_instance"] for r in logged).items():
        assert by_robot[robot]["logged"] == n and by_robot[robot]["pairs"] == 3 * n
    hist = [int(r["count"]) for r in _csv(root / "report/interventions-durations.csv")]
    assert hist == np.bincount(np.clip([int(r["duration_s"]) for r in logged], 0, 59), minlength=60).tolist()
    assert {r["reason"]: r["skipped"] for r in section["preferences"]["skipped"]} == {
        "open_start": logs,
        "similar": sum(range(logs)),
    }


def test_anchor_usage_and_geometry_equal_the_files(builds, full_report):
    root = builds[1]
    ds = {e["episode_id"]: DATASET[e["dataset_id"]] for e in _episodes(root)}
    a = pq.read_table(root / "anchors/assignment.parquet").to_pylist()
    usage = Counter((ds[r["episode_id"]], r["anchor_id"]) for r in a)
    got = {(r["dataset"], int(r["anchor_id"])): int(r["count"]) for r in _csv(root / "report/anchors-usage.csv")}
    assert got == usage
    section = full_report["sections"]["anchors"]
    counts = np.bincount([r["anchor_id"] for r in a], minlength=K)
    assert section["counts"] == counts.tolist()
    overall = section["evenness"][0]
    assert (overall["dataset"], overall["assigned"], overall["unused"]) == ("all", len(a), int((counts == 0).sum()))
    anchors = np.load(root / "anchors/anchors.npy").astype(np.float64)
    scales = {
        n: d["scale"]["scale_m"]
        for n, d in json.loads((root / "stats/normalization.json").read_text())["datasets"].items()
    }
    for r in _csv(root / "report/anchors-geometry.csv")[::97]:
        k, w = int(r["anchor_id"]), int(r["waypoint"]) - 1
        assert float(r["x_m"]) == pytest.approx(anchors[k, w, 0] * scales[r["dataset"]], rel=1e-12)
        assert float(r["dyaw_rad"]) == pytest.approx(anchors[k, w, 2] * np.pi, rel=1e-12)


def test_frames_section_uses_frames(builds, full_report):
    root = builds[1]
    ds = {e["episode_id"]: DATASET[e["dataset_id"]] for e in _episodes(root)}
    per = Counter()
    for f in sorted((root / "frames").glob("*.parquet")):
        per[ds[f.stem]] += pq.read_metadata(f).num_rows
    section = full_report["sections"]["frames"]
    assert {r["dataset"]: r["frames"] for r in section["by_view"]} == per
    assert section["contact_sheets"] == {d: 12 for d in per}
    for d in per:
        assert (root / f"report/frames-sheet_{d}.png").is_file()
        for r in _csv(root / f"report/frames-picks_{d}.csv"):
            ticks = pq.read_table(root / f"frames/{r['episode_id']}.parquet", columns=["tick"]).column("tick")
            assert int(r["tick"]) in ticks.to_pylist()


# --- missing inputs, files, determinism ---------------------------------------------------------


def test_a_build_without_frames_anchors_or_preferences_says_so(builds, bare_report):
    root = builds[0]
    assert not bare_report["inputs"]["frames"] and not bare_report["inputs"]["anchors"]
    sections = bare_report["sections"]
    assert sections["anchors"]["present"] is False and sections["frames"]["present"] is False
    assert sections["interventions"]["preferences"] == {"present": False}
    assert sections["volume"]["total"]["frames"] is None
    page = (root / "report/index.html").read_text()
    for missing, section in (("frames/*.parquet", "frames"), ("anchors/anchors.npy", "anchors"),
                             ("preferences/", "interventions")):  # fmt: skip
        # each with its reason: the manifest (copied from the full build) says those stages ran
        assert re.search(r"<li><code>" + re.escape(missing) + r"</code>: the \w+ stage ran", page), missing
        assert " stage ran" in sections[section]["why_missing"][missing]
    assert sorted(p.name for p in (root / "report").iterdir()) == bare_report["files"]


MANIFEST = {"product": "pretrain", "code": {"stages": {s: "1" for s in ("ingest", "episodes", "video", "labels",
            "normalize", "samples", "report_parts", "anchors", "shard_groups", "shards", "quarantine", "report")}},
            "failures": []}  # fmt: skip


def test_every_absent_input_says_why():
    """Which stage did not deliver an input, and why: not in the product, stopped by --until,
    failed, ran without train samples (the anchors), or no manifest at all."""
    train = pl.DataFrame({"split": ["train", "eval"], "samples": [5, 3]})
    no_train = pl.DataFrame({"split": ["val", "eval"], "samples": [5, 3]})
    assert "not in product 'pretrain'" in absence_reason("preferences/", MANIFEST, train)
    ran = {"ingest": "1", "episodes": "1", "video": "1", "samples": "1"}
    until = {**MANIFEST, "code": {"stages": ran}, "until": "samples"}
    assert absence_reason("anchors/anchors.npy", until, train).endswith("(fleetdata build --until samples)")
    failed = {**MANIFEST, "failures": [{"stage": "anchors", "label": "all", "error": "ValueError: boom"}]}
    assert "failed (1 task(s); first: all: ValueError: boom)" in absence_reason("anchors/anchors.npy", failed, train)
    assert "no train episode has samples" in absence_reason("anchors/anchors.npy", MANIFEST, no_train)
    assert "ran and wrote none" in absence_reason("anchors/anchors.npy", MANIFEST, train)
    assert "no manifest.json" in absence_reason("frames/*.parquet", {}, None)


def test_datasets_without_train_episodes_are_named_with_what_that_means(builds, full_report):
    eps = _episodes(builds[1])
    splits = defaultdict(Counter)
    for e in eps:
        splits[DATASET[e["dataset_id"]]][e["split"]] += 1
    expected = sorted(d for d, c in splits.items() if not c["train"])
    volume = full_report["sections"]["volume"]
    assert sorted(volume["no_train"]) == expected
    assert {r["dataset"]: {k: v for k, v in r.items() if k != "dataset" and v} for r in volume["splits"]} == splits
    page = (builds[1] / "report/index.html").read_text()
    for d in expected:
        assert f"{d} has no train episode" in page and "no train shards" in page


def test_view_coverage_per_dataset_equals_the_views_files(builds, full_report):
    root = builds[1]
    ds = {e["episode_id"]: DATASET[e["dataset_id"]] for e in _episodes(root)}
    per = defaultdict(list)
    for f in sorted((root / "video").glob("*/views.json")):
        for e, v in json.loads(f.read_text())["episodes"].items():
            if v.get("coverage") is not None and e in ds:
                per[ds[e]].append(v["coverage"])
    got = {r["dataset"]: r for r in full_report["sections"]["frames"]["coverage"]}
    assert set(got) == set(per) and per
    for d, values in per.items():
        assert got[d]["episodes"] == len(values) and got[d]["min_coverage"] == min(values)
        assert abs(got[d]["mean_coverage"] - np.mean(values)) <= 5e-7 + 1e-12
        assert got[d]["partial_view_episodes"] == sum(v < 1 for v in values)
    assert (root / "report/frames-coverage_bars.png").is_file() and (root / "report/frames-coverage.csv").is_file()


def test_gallery_samples_name_goal_nearest_anchor_and_speed(builds, full_report):
    """Each gallery sample's goal, nearest anchor (traj_norm against anchors.npy, as the shards
    assign it) and speed (the timeline's v_mps at the tick) equal the build's files."""
    root = builds[1]
    anchors = np.load(root / "anchors/anchors.npy").astype(np.float64)
    picks = [r for r in _csv(root / "report/gallery-picks.csv") if r["kind"] == "sample"]
    assert picks
    for r in picks:
        episode_id, tick = r["key"].rsplit("_", 1)
        s = next(x for x in pq.read_table(root / f"samples/{episode_id}.parquet").to_pylist() if x["tick"] == int(tick))
        t = next(
            x for x in pq.read_table(root / f"timeline/{episode_id}.parquet").to_pylist() if x["tick"] == int(tick)
        )
        traj = np.asarray(s["traj_norm"], np.float64).reshape(20, 3)
        nearest = int((((traj[None, :, :2] - anchors[:, :, :2]) ** 2).sum(axis=(1, 2))).argmin())
        assert int(r["nearest_anchor"]) == nearest
        assert (float(r["goal_x_m"]), float(r["goal_y_m"])) == tuple(np.float32(s["goal_xy_m"]).tolist())
        assert r["goal_source"] == s["goal_source"]
        assert float(r["speed_mps"]) == float(np.float32(t["v_mps"]))
        assert r["top_view"] == str(int(r["truth_in_view"] or 0) == 0).lower()


def test_a_sample_with_no_waypoint_in_view_gets_the_top_view_and_its_context_strip(builds):
    """A trajectory wholly behind the lens: nothing drawn on the frame, so the top view is inset;
    the context strip holds the 11 thumbnails in order (missing frames grey)."""
    root = builds[1]
    view = next(iter(load_views(root).values()))
    rgb = np.full((128, 352, 3), 90, np.uint8)
    behind = np.zeros((20, 3))
    behind[:, 0] = -np.linspace(0.2, 4.0, 20)  # reversing straight back
    thumbs = [context_thumbnail(cv2.imencode(".jpg", np.full((128, 352, 3), 10 * i, np.uint8))[1].tobytes())
              for i in range(11)]  # fmt: skip
    pick = {"traj_m": behind.ravel(), "goal_xy_m": (-5.0, 0.0), "goal_source": "odometry", "speed_mps": -0.8,
            "context": [*thumbs[:10], None], "context_stride": 2}  # fmt: skip
    tile, visible = sample_tile(rgb, view, pick, 7)
    assert visible == [0]
    inset = tile[4 : 4 + TOP_VIEW_PX, 4 : 4 + TOP_VIEW_PX]
    assert (inset == top_view(pick["traj_m"], pick["goal_xy_m"])).all()
    assert tile.shape[1] == 352 * 2 and tile.shape[0] > 256 + 2 * 40
    strip = context_strip(pick["context"], 2, tile.shape[1])
    assert (tile[-strip.shape[0] :] == strip).all()
    cells = (CONTEXT_TICKS + 2) // 2
    cw = (tile.shape[1] - (cells - 1) * 2) // cells
    assert strip[5, cw // 2, 0] < strip[5, cw + 2 + cw // 2, 0]  # older frames (darker) first
    ch = round((128 // 3) * cw / (352 // 3))  # cells keep the thumbnails' aspect
    top, left = ch + 13 + 2, (CONTEXT_TICKS % cells) * (cw + 2)  # the newest, missing frame: second row
    assert (strip[top + ch // 2, left + cw // 2] == 200).all()


def test_an_empty_build_gives_a_page_of_absent_sections(tmp_path: Path):
    (tmp_path / "build").mkdir()
    summary = build_report(tmp_path / "build")
    assert not any(summary["inputs"].values())
    assert all(s["present"] is False for s in summary["sections"].values())
    assert summary["files"] == ["index.html", "summary.json"]
    assert (tmp_path / "build/report/index.html").read_text().count("Not in this build") == len(summary["sections"])


def test_plots_with_nothing_to_draw_become_sentences(builds, tmp_path: Path):
    """Timelines whose ticks are all invalid and hold no frame: no speed, yaw-rate or frame-offset
    value to draw, so the motion and sync sections say so instead of drawing empty axes."""
    root = tmp_path / "build"
    (root / "timeline").mkdir(parents=True)
    shutil.copy(builds[0] / "episodes.parquet", root)
    for f in sorted((builds[0] / "timeline").glob("*.parquet")):
        t = pq.read_table(f)
        for name, value in (("valid", False), ("frame_index", -1)):
            i = t.schema.get_field_index(name)
            t = t.set_column(i, t.schema.field(i), pa.array([value] * t.num_rows, t.schema.field(i).type))
        pq.write_table(t, root / "timeline" / f.name)
    summary = build_report(root)
    assert summary["notes"]["motion"] == [
        "No valid tick or sample holds a finite speed, yaw rate or path: no histogram to draw."
    ]
    assert summary["notes"]["sync"] == ["No tick holds a frame and no sample a GPS goal: no histogram to draw."]
    assert not [f for f in summary["files"] if f.startswith(("motion-", "sync-")) and f.endswith(".png")]
    page = (root / "report/index.html").read_text()
    assert all(html.escape(n) in page for n in (*summary["notes"]["motion"], *summary["notes"]["sync"]))


def test_anchor_usage_falls_back_to_the_samples_anchor_id(builds, tmp_path: Path):
    """Without anchors/, usage comes from samples.anchor_id once the anchor stage has filled it."""
    root = tmp_path / "build"
    (root / "samples").mkdir(parents=True)
    shutil.copy(builds[0] / "episodes.parquet", root)
    expected = Counter()
    ds = {e["episode_id"]: DATASET[e["dataset_id"]] for e in _episodes(root)}
    for f in sorted((builds[0] / "samples").glob("*.parquet")):
        t = pq.read_table(f)
        anchor = (t.column("tick").to_numpy() % 7).astype(np.int16)
        expected.update((ds[f.stem], int(a)) for a in anchor)
        t = t.set_column(t.schema.get_field_index("anchor_id"), t.schema.field("anchor_id"), pa.array(anchor))
        pq.write_table(t, root / "samples" / f.name)
    section = build_report(root)["sections"]["anchors"]
    assert section["usage_source"] == "samples/*.parquet" and section["anchors"] == 7
    got = {(r["dataset"], int(r["anchor_id"])): int(r["count"]) for r in _csv(root / "report/anchors-usage.csv")}
    assert got == expected


def test_same_build_same_bytes_and_stale_files_go(builds, full_report, tmp_path: Path):
    full = builds[1]
    again = build_report(full, tmp_path / "again")
    assert again == full_report
    for name in full_report["files"]:
        assert (tmp_path / "again" / name).read_bytes() == (full / "report" / name).read_bytes(), name
    # Reporting an empty build over the full report removes every file it no longer makes.
    (tmp_path / "empty").mkdir()
    empty = build_report(tmp_path / "empty", tmp_path / "again")
    assert sorted(p.name for p in (tmp_path / "again").iterdir()) == empty["files"] == ["index.html", "summary.json"]
    assert json.loads((tmp_path / "again/summary.json").read_text()) == empty


def test_every_link_on_the_page_exists(builds, full_report):
    report = builds[1] / "report"
    page = (report / "index.html").read_text()
    links = set(re.findall(r'(?:src|href)="([^"#][^"]*)"', page))
    assert links and all((report / link).is_file() for link in links)
    assert {p.name for p in report.glob("*.png")} == {link for link in links if link.endswith(".png")}


# --- the page in a browser ----------------------------------------------------------------------

CHECK_JS = """<script>
window.addEventListener('load', () => {
  const images = [...document.images].map(i => ({src: i.getAttribute('src'), width: i.naturalWidth}));
  const tables = [...document.querySelectorAll('table')].map(t => ({
    caption: t.closest('figure').querySelector('figcaption').textContent.slice(0, 40),
    rows: t.querySelectorAll('tbody tr').length}));
  // what sticks out at this window width: past the page's right edge, or a table wider than its scroll box
  const width = document.documentElement.clientWidth;
  const overflow = [...document.querySelectorAll('table, figure, img, .scroll, p, li, h2')].map(e => ({
    tag: e.tagName, cls: e.className, right: e.getBoundingClientRect().right,
    hidden: e.scrollWidth - e.clientWidth, what: (e.getAttribute('src') || e.textContent).slice(0, 60)}))
    .filter(o => o.right > width + 0.5 || (o.cls === 'scroll' && o.hidden > 1));
  const out = document.createElement('pre');
  out.id = 'report-check';
  out.textContent = JSON.stringify({images, tables, overflow, width,
    page_width: document.documentElement.scrollWidth, sections: document.querySelectorAll('section').length});
  document.body.appendChild(out);
});
</script>"""
CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
]  # containers often have a tiny /dev/shm


LAPTOP_PX = 1366  # a common laptop screen's width
SHOT_PX = 20_000  # tall enough for the test build's whole page


def _chromium() -> str | None:
    return next((p for p in map(shutil.which, ("chromium", "chromium-browser")) if p), None)


@pytest.mark.skipif(_chromium() is None, reason="no chromium binary on PATH (Debian: apt-get install chromium)")
def test_page_renders_in_headless_chromium(builds, full_report, tmp_path: Path):
    """At a common laptop width (1366 px): every image loads, and no table, figure or paragraph
    sticks out of the page or hides columns in its scroll box; a screenshot at that width shows
    nothing in the page's right margin (what the eye would see as a clipped table or label)."""
    site = tmp_path / "site"
    shutil.copytree(builds[1] / "report", site)
    page = (site / "index.html").read_text()
    (site / "check.html").write_text(page.replace("</body>", CHECK_JS + "\n</body>"))
    proc = subprocess.run(
        [
            _chromium(),
            *CHROMIUM_FLAGS,
            f"--user-data-dir={tmp_path / 'profile'}",
            f"--window-size={LAPTOP_PX},900",
            "--dump-dom",
            (site / "check.html").as_uri(),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    found = re.search(r'<pre id="report-check">(.*?)</pre>', proc.stdout, re.S)
    assert found, f"no check output from chromium (rc {proc.returncode}): {proc.stderr[-2000:]}"
    check = json.loads(html.unescape(found.group(1)))
    assert check["sections"] == len(full_report["sections"])
    assert len(check["images"]) == page.count("<img ") > 0
    assert [i for i in check["images"] if i["width"] <= 0] == []
    # the gallery: a sheet of samples per dataset, the anchors, the intervention pairs; each image loaded
    gallery = {i["src"]: i["width"] for i in check["images"] if i["src"].startswith("gallery-")}
    sheets = {f"gallery-samples_{d}.png" for d in ("fleet", "scand_jackal", "scand_spot", "sacson")}
    assert set(gallery) == sheets | {"gallery-anchors.png", "gallery-pairs.png"}
    assert all(width > 0 for width in gallery.values())
    assert check["tables"] and [t for t in check["tables"] if t["rows"] == 0] == []
    assert check["width"] <= LAPTOP_PX and check["page_width"] <= check["width"]
    assert check["overflow"] == []
    shot = tmp_path / "report.png"
    subprocess.run(
        [
            _chromium(),
            *CHROMIUM_FLAGS,
            "--hide-scrollbars",
            f"--user-data-dir={tmp_path / 'profile'}",
            f"--window-size={LAPTOP_PX},{SHOT_PX}",
            f"--screenshot={shot}",
            (site / "index.html").as_uri(),
        ],
        capture_output=True,
        timeout=180,
    )
    image = cv2.imread(str(shot))
    assert image is not None and image.shape[1] == LAPTOP_PX
    content = np.flatnonzero((image < 245).any(axis=(0, 2)))  # columns holding anything but white
    # the page's body is centred at most 1120 px wide plus padding: nothing may reach into the margins
    assert content.min() >= (LAPTOP_PX - 1120) / 2 - 30 and content.max() <= (LAPTOP_PX + 1120) / 2 + 30
