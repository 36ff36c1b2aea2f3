"""Scale model: the wall time and cost of a full SideWalks-300 build on N dask workers, projected
from measured per-stage throughputs.

``run_bench(hours=300, workers=64, quick=False, measured=None, price=USD_PER_WORKER_HOUR) -> dict``
(``fleetdata bench plan --json``) takes its measurements from ``measured``, a JSON file holding the
output of ``fleetdata bench e2e --json`` or of ``bench all --json`` (its ``"e2e"`` key), optionally
with ``"scale"`` (``bench scale --json``: its ``seconds_per_task``) and ``"anchors"`` (``bench
anchors --n 2e7 --json``: its ``ours_s``) beside it; without a file it runs ``bench e2e`` now.
:func:`project` is the model alone, a pure function of such a dict.

The model, stage by stage of the ``pretrain`` product of :mod:`fleetdata.dags.graph`:

- task seconds: the measured summed task seconds of each stage, scaled linearly from the hours of
  video the measurement built to ``hours`` (every stage's input, logs, frames and samples, grows
  with the hours); anchors from ``bench anchors`` at its largest size when given, scaled by samples;
- stage wall seconds: a per-source stage (one task per ~22 s segment) spreads its task seconds over
  min(workers, segments) workers; a reduction is one task on one worker, its task seconds;
- build wall = max(critical path, work bound) + scheduler: the critical path is the longest chain
  of stage wall seconds through the stages' dependencies (each stage a barrier); the work bound is
  every task second over the workers (per-source stages that run side by side share the workers);
  the scheduler dispatches every task one after another at ``seconds_per_task``;
- cost: every worker is held (and paid) for the whole wall time, at a price per worker-hour.
"""

from __future__ import annotations

import json
from pathlib import Path

from fleetdata.bench.e2e import run_bench as e2e_bench
from fleetdata.dags.graph import PRODUCTS, STAGES

# SideWalks-300: 300 h of 1920x1080 20 Hz fisheye H.264 in 48,508 segments from 281 robots.
SIDEWALKS_HOURS = 300.0
SIDEWALKS_SEGMENTS = 48_508
SIDEWALKS_ROBOTS = 281
SIDEWALKS_SAMPLES = 20_000_000  # the samples the anchors cluster (bench anchors --n 2e7)
SEGMENT_S = SIDEWALKS_HOURS * 3600 / SIDEWALKS_SEGMENTS  # ~22.3 s of video per segment
RATE_HZ = 20.0
PRODUCT = "pretrain"  # the product bench e2e builds

# One worker = one core: half of an AWS c7i.large (2 vCPU, on-demand us-east-1, $0.08925/h in
# 2025), i.e. a 1-vCPU share; spot or reserved capacity costs a third to a half of it.
USD_PER_WORKER_HOUR = 0.0446
# Dask's documented overhead per task (200 us to 1 ms); the upper end when bench scale is not given.
DEFAULT_SECONDS_PER_TASK = 1e-3
SWEEP_WORKERS = (8, 16, 32, 64, 128, 256)

# How each stage's task seconds grow with the build; all are taken as linear in the hours of video.
SCALING = {
    "ingest": "per segment: linear in hours of video (one task per segment)",
    "video": "per segment: linear in frames decoded and remapped (one task per segment)",
    "labels": "per segment: linear in ticks (one task per segment)",
    "samples": "per segment: linear in samples (one task per segment)",
    "preferences": "per segment: linear in ticks searched for takeovers (one task per segment)",
    "episodes": "one task: linear in segments (one episode table merged per segment)",
    "normalize": "one task: linear in segments (per-segment statistics merged)",
    "anchors": "one task: linear in samples (each k-means iteration visits every sample once)",
    "shards": "one task: linear in frames (every frame written once per shard format)",
    "quarantine": "one task: linear in segments (one quarantine table merged per segment)",
    "report": "one task: linear in samples and frames (its queries); its plots are fixed cost, so an upper bound",
}


def stage_graph(product: str = PRODUCT) -> dict[str, tuple[bool, tuple[str, ...]]]:
    """Stage name -> (per_source, the stages it waits for), in the product's order (a topological
    order), as :class:`fleetdata.dags.graph.GraphBuilder` wires them: a per-source stage waits for its
    ``needs`` (by default the previous per-source stage) and the reduction it ``uses``; a reduction
    for the stages it reduces."""
    names = PRODUCTS[product].stages
    graph: dict[str, tuple[bool, tuple[str, ...]]] = {}
    last = None  # the latest per-source stage
    for name in names:
        stage = STAGES[name]
        if stage.per_source:
            needs = stage.needs if stage.needs is not None else ((last,) if last else ())
            graph[name] = (True, (*needs, *((stage.uses,) if stage.uses else ())))
            last = name
        else:
            graph[name] = (False, tuple(s for s in stage.after if s in names))
    return graph


def _parts(measured: dict) -> tuple[dict, dict, dict]:
    """(e2e, scale, anchors) of a measured dict: ``bench e2e`` output, or a dict holding it under
    ``"e2e"``; ``scale`` and ``anchors`` are {} when absent. Raises ValueError if e2e's stage
    seconds or built frames are missing."""
    if not isinstance(measured, dict):
        raise ValueError("measured results must be a JSON object")
    e2e = measured.get("e2e", measured)
    if not isinstance(e2e, dict) or not isinstance(e2e.get("stage_task_s"), dict):
        raise ValueError("no bench e2e results: expected 'stage_task_s' (bench e2e --json) or an 'e2e' key")
    missing = [s for s in stage_graph() if s not in e2e["stage_task_s"]]
    if missing:
        raise ValueError(f"bench e2e results lack the task seconds of stages {', '.join(missing)}")
    if not e2e.get("data", {}).get("frames_built", 0) > 0:
        raise ValueError("bench e2e results lack data.frames_built (> 0)")
    extras = {k: measured.get(k) or {} for k in ("scale", "anchors")}
    bad = [k for k, v in extras.items() if not isinstance(v, dict)]
    if bad:
        raise ValueError(f"'{bad[0]}' must be a JSON object (the output of bench {bad[0]} --json)")
    return e2e, extras["scale"], extras["anchors"]


def _target(hours: float) -> dict:
    """The build to project: SideWalks-300's segments, frames and samples, scaled to ``hours``."""
    return {
        "hours": hours,
        "segments": max(1, round(hours * 3600 / SEGMENT_S)),
        "segment_s": round(SEGMENT_S, 2),
        "frames": round(hours * 3600 * RATE_HZ),
        "samples": round(SIDEWALKS_SAMPLES * hours / SIDEWALKS_HOURS),
        "robots": SIDEWALKS_ROBOTS,
        "size": [1920, 1080],
        "rate_hz": RATE_HZ,
    }


def _anchors_fit_s(anchors: dict) -> tuple[int, float] | None:
    """(samples, seconds) of ``bench anchors`` at its largest size, or None when not measured."""
    sizes = {int(float(n)): s for n, s in (anchors.get("ours_s") or {}).items()}
    if not sizes:
        return None
    largest = max(sizes)
    return largest, float(sizes[largest])


def _task_s(e2e: dict, anchors: dict, target: dict) -> tuple[dict[str, float], list[str]]:
    """Projected task seconds per stage at the target size, and the notes on where each came from."""
    measured_h = e2e["data"]["frames_built"] / RATE_HZ / 3600
    factor = target["hours"] / measured_h
    task_s = {s: float(e2e["stage_task_s"][s]) * factor for s in stage_graph()}
    notes = [f"every stage's measured task seconds x {factor:.1f} ({target['hours']} h / {measured_h:.4f} h built)"]
    fit = _anchors_fit_s(anchors)
    if fit is None:
        notes.append(
            "anchors: from the e2e build, scaled linearly; pass `bench anchors --n 2e7 --json` under an "
            "'anchors' key for a measurement at SideWalks-300's sample count"
        )
    else:
        samples, fit_s = fit
        task_s["anchors"] = fit_s * target["samples"] / samples
        notes.append(
            f"anchors: bench anchors' fit at {samples} samples ({fit_s:.2f} s, up to 8 threads as in the build), x "
            f"{target['samples'] / samples:.3g} to {target['samples']} samples; the stage's I/O not included"
        )
    if factor > 1000:
        notes.append(
            f"the scale factor {factor:.0f} also multiplies fixed costs (imports, tiny reads, the report's "
            "plots): reductions are upper bounds; a longer bench e2e (5 min without --quick) tightens them"
        )
    return task_s, notes


def _stage_wall_s(task_s: dict[str, float], workers: int, segments: int) -> dict[str, float]:
    """Wall seconds of each stage alone: per-source stages over min(workers, segments) workers,
    reductions as one task."""
    graph = stage_graph()
    spread = min(workers, segments)
    return {s: task_s[s] / spread if graph[s][0] else task_s[s] for s in graph}


def critical_path(wall_s: dict[str, float]) -> tuple[list[str], float]:
    """The longest chain of stage wall seconds through the dependencies of :func:`stage_graph`
    (each stage starts when every stage it waits for has finished): (its stages, its seconds)."""
    finish: dict[str, float] = {}
    before: dict[str, str | None] = {}
    for name, (_, deps) in stage_graph().items():
        prev = max(deps, key=lambda d: finish[d], default=None)
        before[name] = prev
        finish[name] = (finish[prev] if prev else 0.0) + wall_s[name]
    last: str | None = max(finish, key=lambda s: finish[s])
    end_s = finish[last]
    path = []
    while last is not None:
        path.append(last)
        last = before[last]
    return path[::-1], end_s


def _bottleneck(task_s: dict, wall_s: dict, path: list[str], work_bound: bool, spread: int) -> tuple[str, str]:
    """(stage, one-line reason): the stage that takes the most worker time when the workers are
    saturated, else the critical-path stage with the most wall seconds (``spread``: the workers a
    per-source stage runs on)."""
    graph = stage_graph()
    if work_bound:
        stage = max(task_s, key=lambda s: task_s[s])
        share = task_s[stage] / sum(task_s.values())
        return stage, f"workers saturated: {stage} is {share:.0%} of all task-hours; more workers shorten the build"
    stage = max(path, key=lambda s: wall_s[s])
    hours = wall_s[stage] / 3600
    if graph[stage][0]:
        return stage, f"critical path: {stage}'s segments take {hours:.2f} h spread over {spread} workers"
    return stage, f"critical path: {stage} is one task of {hours:.2f} h that more workers do not shorten"


def _schedule(task_s: dict[str, float], target: dict, workers: int, seconds_per_task: float, price: float) -> dict:
    """The build on ``workers`` workers: stage wall seconds, wall time, worker-hours, cost, bottleneck."""
    wall_s = _stage_wall_s(task_s, workers, target["segments"])
    path, path_s = critical_path(wall_s)
    work_s = sum(task_s.values()) / workers
    graph = stage_graph()
    tasks = sum(target["segments"] if per_source else 1 for per_source, _ in graph.values())
    scheduler_s = tasks * seconds_per_task
    total_s = max(path_s, work_s) + scheduler_s
    stage, reason = _bottleneck(task_s, wall_s, path, work_s > path_s, min(workers, target["segments"]))
    worker_h = workers * total_s / 3600
    return {
        "wall_s": total_s,
        "wall_h": total_s / 3600,
        "critical_path": path,
        "critical_path_s": path_s,
        "work_bound_s": work_s,
        "scheduler_s": scheduler_s,
        "tasks": tasks,
        "limited_by": "worker throughput" if work_s > path_s else "critical path",
        "worker_hours": worker_h,
        "utilisation": sum(task_s.values()) / 3600 / worker_h,
        "cost_usd": worker_h * price,
        "bottleneck": stage,
        "bottleneck_reason": reason,
        "stage_wall_s": wall_s,
    }


def _rounded(value):
    """``value`` with floats rounded to 4 significant digits, recursively (JSON readability)."""
    if isinstance(value, float):
        return float(f"{value:.4g}")
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_rounded(v) for v in value]
    return value


def project(
    measured: dict,
    hours: float = SIDEWALKS_HOURS,
    workers: int = 64,
    price: float = USD_PER_WORKER_HOUR,
    source: str = "given dict",
) -> dict:
    """Project a build of ``hours`` hours of video on ``workers`` one-core workers at ``price`` USD per
    worker-hour from ``measured`` (``bench e2e`` output, or a dict with it under ``"e2e"`` and
    optionally ``"scale"`` and ``"anchors"``; see the module docstring). Returns a JSON-ready dict:
    ``wall_h``, ``worker_hours``, ``cost_usd``, ``bottleneck`` (+ ``bottleneck_reason``), ``stages``
    (per stage: projected ``task_h``, ``wall_s`` alone on the workers, ``share`` of the build's wall,
    ``on_critical_path``, ``scaling``), the critical path, ``sweep`` (the same at other worker
    counts, in order), ``measured`` (provenance, ``source`` naming where it came from) and ``assumptions``.
    Raises ValueError when ``measured`` lacks what the model needs."""
    e2e, scale, anchors = _parts(measured)
    target = _target(hours)
    task_s, notes = _task_s(e2e, anchors, target)
    if "seconds_per_task" in scale:
        seconds_per_task, per_task_from = float(scale["seconds_per_task"]), "bench scale (seconds_per_task)"
    else:
        seconds_per_task = DEFAULT_SECONDS_PER_TASK
        per_task_from = f"default {DEFAULT_SECONDS_PER_TASK} s: dask's documented per-task overhead, no bench scale"
    run = _schedule(task_s, target, workers, seconds_per_task, price)
    graph = stage_graph()
    stages = {
        s: {
            "per_source": graph[s][0],
            "task_h": task_s[s] / 3600,
            "wall_s": run["stage_wall_s"][s],
            "share": run["stage_wall_s"][s] / run["wall_s"],
            "on_critical_path": s in run["critical_path"],
            "measured_task_s": e2e["stage_task_s"][s],
            "scaling": SCALING[s],
        }
        for s in graph
    }
    # A list, not a dict keyed by worker count: it keeps its order in sorted-key JSON.
    sweep = [
        {"workers": n}
        | {
            k: v
            for k, v in _schedule(task_s, target, n, seconds_per_task, price).items()
            if k in ("wall_h", "worker_hours", "cost_usd", "utilisation", "limited_by", "bottleneck")
        }
        for n in sorted({*SWEEP_WORKERS, workers})
    ]
    data = e2e["data"]
    result = {
        **{k: v for k, v in run.items() if k != "stage_wall_s"},
        "workers": workers,
        "usd_per_worker_hour": price,
        "target": target,
        "stages": stages,
        "sweep": sweep,
        "measured": {
            "source": source,
            "cpu_count": e2e.get("cpu_count"),
            "frames_built": data["frames_built"],
            "video_minutes": data.get("video_minutes"),
            "logs": data.get("logs"),
            "build_s": e2e.get("build_s"),
            "load_avg_1min": e2e.get("load_avg_1min"),
            "seconds_per_task": seconds_per_task,
            "seconds_per_task_from": per_task_from,
        },
        "assumptions": [
            *notes,
            "one worker = one core; measured task seconds are core-seconds (bench e2e runs one worker per core)",
            "per-source stages: one task per segment, spread over min(workers, segments) workers",
            "reductions: one task each on one worker; they do not parallelise",
            "stages are barriers on the critical path (a per-source stage waits for all of the one before; "
            "pessimistic where segments could pipeline)",
            "wall = max(critical path, all task seconds / workers) + tasks x seconds_per_task (dispatch, serial)",
            f"cost: all {workers} workers paid for the whole wall at {price} USD per worker-hour; "
            "storage, network and the scheduler's node not included",
            "inputs already on local or fast network disk; reading 300 h of H.264 is not timed separately",
        ],
    }
    return _rounded(result)


def load_measured(path: str | Path) -> dict:
    """The measured results in the JSON file ``path``, checked for what :func:`project` needs.
    Raises ValueError naming the file when it cannot be read, is not JSON or lacks e2e results."""
    try:
        measured = json.loads(Path(path).read_text(encoding="utf-8"))
        _parts(measured)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, ValueError) as exc:
        raise ValueError(f"{path}: not usable as bench plan measurements: {exc}") from exc
    return measured


def run_bench(
    hours: float = SIDEWALKS_HOURS,
    workers: int = 64,
    quick: bool = False,
    measured: str | None = None,
    price: float = USD_PER_WORKER_HOUR,
) -> dict:
    """:func:`project` from the file ``measured`` or, without one, from ``bench e2e`` run now
    (``quick``: its 1-minute set, ~2 minutes)."""
    if measured is not None:
        return project(load_measured(measured), hours, workers, price, source=str(measured))
    return project(e2e_bench(quick=quick), hours, workers, price, source=f"measured now (bench e2e, quick={quick})")
