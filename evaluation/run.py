"""Open-loop evaluation of one build's split: a reference predictor or a predictions file -> metrics.

:func:`evaluate_build` reads the samples of ``split`` (:func:`fleetdata.evaluation.samples.read_split`),
gets K candidates per sample from a reference predictor (:data:`fleetdata.evaluation.predictors.PREDICTORS`)
or a predictions file (:mod:`fleetdata.evaluation.predictions`), computes every metric of
:mod:`fleetdata.evaluation.metrics` against the samples' ``traj_m`` and returns a JSON-ready dict::

    {"split", "predictor" (name or null), "predictions" (path or null), "n_samples", "K",
     "overall": {minADE, minFDE, L2, minMOE, mAP, miss_rate, n, n_moe},
     "by_dataset": {name: {...}}, "by_embodiment": {name: {...}},
     "thresholds": {...}, "definitions": {metric: one line},
     "note": what a reference predictor's numbers mean (NOTES; null for the others and for files)}

The speed at t that scales the match thresholds is |v| of the last context interval's unicycle
(:func:`fleetdata.evaluation.predictors.current_motion`). Samples are predicted and scored in
blocks of :data:`BLOCK_SAMPLES`, so only one block's candidates are ever widened to float64.
:func:`render_table` prints the result.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path

import numpy as np

from .metrics import WAYMO_3S, MatchThresholds, SampleMetrics, concat, per_sample, summarize
from .predictions import read_predictions
from .predictors import PREDICTORS, current_motion
from .samples import group_names, read_split

DEFINITIONS = {
    "minADE": "min over the K candidates of the mean xy L2 distance to the truth over the 20 waypoints, m "
    "(Waymo Open Motion / nuScenes minADE_K)",
    "minFDE": "min over the K candidates of the xy L2 distance at the last waypoint (4 s), m (Waymo / nuScenes)",
    "L2": "the top-scored candidate's mean xy L2 distance over the 20 waypoints, m (horizon-averaged planning L2)",
    "minMOE": "orientation error of the min-ADE candidate: the largest angle over the waypoints between "
    "predicted and true waypoint directions from the robot, deg, skipping true waypoints within 0.1 m of it; "
    "samples whose truth ends > 1 m away (CityWalker, Liu et al. CVPR 2025, MAOE)",
    "mAP": "Waymo Open Motion mAP at 4 s: per motion-type bucket AP of the score-ranked candidates (only the "
    "first match per sample is a true positive), mean over buckets with samples (Ettinger et al. ICCV 2021)",
    "miss_rate": "share of samples with no candidate within the speed-scaled lateral/longitudinal thresholds "
    "at 4 s (Waymo miss rate, its 3 s thresholds)",
}
# What a reader of a reference predictor's numbers must know (the report's "note", the table's last line).
NOTES = {
    "nearest_anchor": "nearest_anchor is an oracle of the anchors, not of the task: the one anchor nearest the "
    "truth, so its error is how finely the 64 anchors (fitted on train, scaled per dataset) quantise this "
    "split's trajectories. It can score below constant_velocity, which extrapolates each sample's own current "
    "motion; it bounds methods that output one anchor as it is, not a policy that refines its anchor.",
}
BLOCK_SAMPLES = 4096  # samples evaluated at a time: K=64 float64 candidates of a block take ~126 MB
_COLUMNS = ("n", "minADE", "minFDE", "L2", "minMOE", "mAP", "miss_rate")


def _groups(m: SampleMetrics, ids: np.ndarray, names: dict[int, str]) -> dict[str, dict]:
    return {
        names.get(int(i), str(int(i))): summarize(m.subset(ids == i)).to_dict()
        for i in sorted(np.unique(ids), key=lambda i: names.get(int(i), str(int(i))))
    }


def evaluate_build(
    build: Path,
    predictor: str | None = None,
    predictions: Path | None = None,
    split: str = "eval",
    thresholds: MatchThresholds = WAYMO_3S,
) -> dict:
    """The metrics of ``split``'s samples for one reference predictor (a key of ``PREDICTORS``)
    or one predictions file: exactly one of the two. Raises ValueError (its message fit for a
    command line) for neither or both, an unknown predictor, a split without samples, a build
    without anchors for the anchor predictors, or a predictions file that is unreadable, breaks
    its schema or lacks samples of the split."""
    build = Path(build)
    if (predictor is None) == (predictions is None):
        raise ValueError("give exactly one of a reference predictor and a predictions file")
    if predictor is not None and predictor not in PREDICTORS:
        raise ValueError(f"unknown predictor {predictor!r}; known: {', '.join(PREDICTORS)}")
    samples = read_split(build, split)
    if len(samples) == 0:
        raise ValueError(f"{build}: no samples in split {split!r}")
    if predictor is not None:
        predict = PREDICTORS[predictor](build)
    else:
        assert predictions is not None  # exactly one of the two, checked above
        rows = read_predictions(predictions, list(samples.keys))
    parts = []
    for start in range(0, len(samples), BLOCK_SAMPLES):
        block = samples.rows(start, start + BLOCK_SAMPLES)
        if predictor is not None:
            pred = predict(block)
            # At the predictions file's precision (float32): a predictor written to a file and read
            # back scores exactly the same.
            candidates, scores = (np.asarray(a, np.float32).astype(np.float64) for a in (pred.candidates, pred.scores))
        else:
            candidates, scores = rows.block(start, start + len(block))
        v_mps, _ = current_motion(block.vo, block.context_stride)
        parts.append(per_sample(block.traj_m, candidates, scores, np.abs(v_mps), thresholds))
    m = concat(parts)
    datasets, embodiments = group_names(build)
    return {
        "split": split,
        "predictor": predictor,
        "predictions": None if predictions is None else str(predictions),
        "n_samples": len(samples),
        "K": int(m.scores.shape[1]),
        "overall": summarize(m).to_dict(),
        "by_dataset": _groups(m, samples.dataset_id, datasets),
        "by_embodiment": _groups(m, samples.embodiment_id, embodiments),
        "thresholds": asdict(thresholds),
        "definitions": DEFINITIONS,
        "note": None if predictor is None else NOTES.get(predictor),
    }


def _cell(value: float | int | None) -> str:
    if value is None:
        return "-"
    return str(value) if isinstance(value, int) else f"{value:.3f}"


def render_table(report: dict) -> str:
    """A plain-text table of an :func:`evaluate_build` result: one row overall, then one per
    dataset and per embodiment (minADE, minFDE, L2 in m; minMOE in degrees)."""
    source = report["predictor"] or report["predictions"]
    rows = [("overall", report["overall"])]
    rows += [(f"dataset {name}", v) for name, v in report["by_dataset"].items()]
    rows += [(f"embodiment {name}", v) for name, v in report["by_embodiment"].items()]
    cells = [["group", *_COLUMNS]] + [[name, *(_cell(v[c]) for c in _COLUMNS)] for name, v in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(cells[0]))]
    lines = [f"split {report['split']} · {source} · K={report['K']} · {report['n_samples']} samples"]
    lines += ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths))) for r in cells]
    if report.get("note"):
        lines.append(f"note: {report['note']}")
    return "\n".join(lines)
