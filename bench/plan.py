"""Scale model: the wall time, utilisation and cost of a full SideWalks-300 build on N dask workers,
projected stage by stage from measured fixed and per-hour costs.

``run_bench(hours=300, workers=64, quick=False, measured=None, price=USD_PER_WORKER_HOUR) -> dict``
(``fleetdata bench plan --json``) takes its measurements from ``measured``: one or more JSON files
holding ``fleetdata bench e2e --sizes A,B --json`` (two sizes in one run), two ``bench e2e --json``
outputs, or ``bench all --json`` (its ``"e2e"`` key); beside them, optionally, ``"scale"``
(``bench scale --json``: ``seconds_per_task``, and ``reductions: {stage: seconds}`` measured at
``segments``) and ``"anchors"`` (``bench anchors --n 2e7 --json``: ``ours_s``, ``ours_cpu_s``).
Without a file it runs ``bench e2e`` at two quick sizes now. :func:`project` is the model alone, a
pure function of such a dict.

The model, stage by stage of the product's graph in :mod:`fleetdata.dags.graph` (whatever stages it
has: each one's kind comes from its ``StageDef`` flags):

- fit: per stage, the summed task seconds of each measured size against its hours of video,
  ``task_s(h) = fixed_s + per_hour_s * h`` by least squares (two sizes: the exact line); a negative
  part is clamped to 0 and the stage says so (``clamped``); one size: a line through 0;
- at the target: a per-source stage (one task per ~22 s segment) or a grouped stage (one task per
  shard group, ``groups`` of them, sources hashed into groups) runs on ``parallel`` =
  min(workers, tasks) workers; its fixed part is a per-worker warm-up (imports, first-task setup:
  each of its workers pays the measured fixed seconds per measured worker once); its per-hour part
  spreads over the tasks; a grouped stage waits for its most loaded group (balls-into-bins maximum)
  in ceil(groups / workers) rounds. A reduction is one task on one worker: its fit, or where a
  measurement at scale exists (``bench scale``'s ``reductions``, ``bench anchors``) the fit's fixed
  part plus that measurement in place of the per-hour extrapolation;
- schedule: a fluid simulation of the stages on ``workers`` workers: a stage starts when every stage
  it waits for has finished (dependencies, and the runner's wait for a reduction another stage
  ``uses`` before it submits the later stages), ready stages take free workers by the runner's
  priority (later stages first, the video last), each up to the workers it can use. Wall = that
  makespan + every task dispatched one after another at ``seconds_per_task``. Utilisation = busy
  worker-seconds / (workers x wall). The two lower bounds are reported beside it: the critical path
  (longest chain of stage walls alone) and the work bound (busy worker-seconds / workers); the
  larger one names what bounds the build and the stage that dominates it;
- cost: every worker is held (and paid) for the whole wall time, at a price per worker-hour.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from fleetdata.bench.e2e import run_sizes
from fleetdata.dags.graph import PRODUCTS, STAGES, Product, StageDef

# SideWalks-300: 300 h of 1920x1080 20 Hz fisheye H.264 in 48,508 segments from 281 robots.
SIDEWALKS_HOURS = 300.0
SIDEWALKS_SEGMENTS = 48_508
SIDEWALKS_ROBOTS = 281
SIDEWALKS_SAMPLES = 20_000_000  # the samples the anchors cluster (bench anchors --n 2e7)
SEGMENT_S = SIDEWALKS_HOURS * 3600 / SIDEWALKS_SEGMENTS  # ~22.3 s of video per segment
RATE_HZ = 20.0
PRODUCT = "pretrain"  # the product bench e2e builds
DEFAULT_GROUPS = 64  # shards.groups: the grouped stages' task count
# bench plan without --measured measures these sizes now (minutes; 30 s segments, so tasks grow with hours).
SIZES_MINUTES, QUICK_SIZES_MINUTES = (1.0, 5.0), (1.0, 2.0)

# One worker = one core: half of an AWS c7i.large (2 vCPU, on-demand us-east-1, $0.08925/h in
# 2025), i.e. a 1-vCPU share; spot or reserved capacity costs a third to a half of it.
USD_PER_WORKER_HOUR = 0.0446
# Dask's documented overhead per task (200 us to 1 ms); the upper end when bench scale is not given.
DEFAULT_SECONDS_PER_TASK = 1e-3
SWEEP_WORKERS = (8, 16, 32, 64, 128, 256)
# Issue #28's done-when at 64 workers.
GOAL_WALL_H, GOAL_UTILISATION, GOAL_WORKERS = 1.5, 0.7, 64

# What each stage's cost grows with; a stage not named here gets its kind's description.
SCALING = {
    "ingest": "per segment: linear in hours of video",
    "video": "per segment: linear in frames decoded and remapped",
    "labels": "per segment: linear in ticks",
    "samples": "per segment: linear in samples",
    "preferences": "per segment: linear in ticks searched for takeovers",
    "report_parts": "per segment: linear in its timeline, frames and samples (the report's partials)",
    "episodes": "one task: linear in segments (one episode table merged per segment)",
    "normalize": "one task: linear in segments (per-segment statistics merged)",
    "anchors": "one task: linear in samples (each k-means iteration visits every sample once)",
    "shard_groups": "per shard group: linear in frames (every frame written once per shard format)",
    "shards": "one task: linear in groups and parts (the split indexes merged)",
    "quarantine": "one task: linear in segments (one quarantine table merged per segment)",
    "report": "one task: the merge of per-source partials plus fixed-cost plots",
}
KIND_SCALING = {
    "per_source": "per segment: linear in hours of video",
    "grouped": "per shard group: linear in hours of video",
    "reduction": "one task: fixed part plus linear in hours of video",
}


class Node(NamedTuple):
    """A stage of the model's graph: ``kind`` (per_source | grouped | reduction), the stages it waits
    for, and its priority among ready stages (higher first, as the runner orders them)."""

    kind: str
    deps: tuple[str, ...]
    priority: int


def stage_kind(stage: StageDef) -> str:
    """per_source, grouped or reduction, from the stage's flags."""
    if getattr(stage, "grouped", False) or getattr(stage, "group_count", None) is not None:
        return "grouped"
    return "per_source" if stage.per_source else "reduction"


def default_groups(product: str = PRODUCT) -> int:
    """The groups of the product's first grouped stage with default params (``shards.groups``), or
    DEFAULT_GROUPS when it has none."""
    for name in PRODUCTS[product].stages:
        count = getattr(STAGES[name], "group_count", None)
        if count is not None:
            return int(count({}))
    return DEFAULT_GROUPS


def stage_graph(product: str | Product = PRODUCT, stages: dict[str, StageDef] | None = None) -> dict[str, Node]:
    """Stage name -> :class:`Node`, in the product's order (a topological order), as the runner runs
    them: a per-source stage waits for its ``needs`` (by default the previous per-source stage) and
    the reduction it ``uses``; a grouped stage or reduction for the stages it reduces (``after``) and
    reads; and every stage after one that ``uses`` a reduction for that reduction too (the runner
    waits for it before submitting further)."""
    prod = PRODUCTS[product] if isinstance(product, str) else product
    defs = STAGES if stages is None else stages
    names = prod.stages
    graph: dict[str, Node] = {}
    last = None  # the latest per-source stage
    waited: list[str] = []  # reductions the runner has waited for before submitting
    for depth, name in enumerate(names):
        stage = defs[name]
        kind = stage_kind(stage)
        if stage.uses and stage.uses in names and stage.uses not in waited:
            waited.append(stage.uses)
        if kind == "per_source":
            needs = stage.needs if stage.needs is not None else ((last,) if last else ())
            deps = (*needs, *waited)
            last = name
        else:
            deps = (*stage.after, *stage.reads, *(stage.needs or ()), *waited)
        deps = tuple(dict.fromkeys(d for d in deps if d in names and d != name))
        graph[name] = Node(kind, deps, depth if stage.priority is None else stage.priority)
    return graph


@dataclass(frozen=True)
class Fit:
    """A stage's measured cost line: summed task seconds = fixed_s + per_hour_s x hours of video."""

    fixed_s: float
    per_hour_s: float
    clamped: str | None  # which part was negative and set to 0, if any
    points: tuple[tuple[float, float], ...]  # (hours, summed task seconds) measured


def fit_line(points: list[tuple[float, float]]) -> Fit:
    """Least-squares ``seconds = fixed_s + per_hour_s * hours`` through ``points`` (hours, seconds):
    two points give the exact line, one a line through 0. A negative slope is clamped to 0 (the
    fixed part is then the mean), a negative intercept to 0 (the slope then the least-squares line
    through 0); ``clamped`` says which."""
    hours = np.array([p[0] for p in points], dtype=np.float64)
    secs = np.array([p[1] for p in points], dtype=np.float64)
    pts = tuple((float(h), float(s)) for h, s in points)
    if len(points) == 1:
        return Fit(0.0, float(secs[0] / hours[0]), None, pts)
    per_hour, fixed = np.polyfit(hours, secs, 1)
    if per_hour < 0:
        return Fit(float(secs.mean()), 0.0, f"per_hour_s {per_hour:.3g} < 0 set to 0 (fixed = mean)", pts)
    if fixed < 0:
        through_0 = float(hours @ secs / (hours @ hours))
        return Fit(0.0, through_0, f"fixed_s {fixed:.3g} < 0 set to 0 (line through 0)", pts)
    return Fit(float(fixed), float(per_hour), None, pts)


def _runs(measured: dict) -> list[dict]:
    """The bench e2e runs of a measured dict (``runs`` of ``bench e2e --sizes``, a list, one run, or
    any of these under ``"e2e"``). Raises ValueError if there are none."""
    e2e = measured.get("e2e", measured)
    runs = e2e.get("runs") if isinstance(e2e, dict) and "runs" in e2e else e2e
    runs = runs if isinstance(runs, list) else [runs]
    if not runs or not all(isinstance(r, dict) and isinstance(r.get("stage_task_s"), dict) for r in runs):
        raise ValueError(
            "no bench e2e results: expected 'stage_task_s' (bench e2e --json), 'runs' (bench e2e --sizes) "
            "or an 'e2e' key"
        )
    return runs


def _hours(run: dict) -> float:
    """Hours of 20 Hz video a bench e2e run built. Raises ValueError when it built none."""
    frames = run.get("data", {}).get("frames_built", 0)
    if not frames > 0:
        raise ValueError("bench e2e results lack data.frames_built (> 0)")
    return frames / RATE_HZ / 3600


def _parts(measured: dict, graph: dict[str, Node]) -> tuple[list[dict], dict, dict]:
    """(e2e runs sorted by hours built, scale, anchors) of a measured dict, checked: every stage of
    ``graph`` measured in every run, sizes distinct by at least 10% of hours; ``scale`` and
    ``anchors`` are {} when absent. Raises ValueError naming what is missing."""
    if not isinstance(measured, dict):
        raise ValueError("measured results must be a JSON object")
    runs = sorted(_runs(measured), key=_hours)
    for run in runs:
        missing = [s for s in graph if s not in run["stage_task_s"]]
        if missing:
            raise ValueError(
                f"bench e2e results lack the task seconds of stages {', '.join(missing)} (re-run bench e2e)"
            )
    hours = [_hours(r) for r in runs]
    if any(b < 1.1 * a for a, b in zip(hours, hours[1:])):
        raise ValueError(
            f"bench e2e sizes built {', '.join(f'{h * 60:.2f}' for h in hours)} minutes: too close to fit a "
            "fixed and a per-hour part (use sizes of 1 minute or more, e.g. --sizes 1,4)"
        )
    extras = {k: measured.get(k) or {} for k in ("scale", "anchors")}
    bad = [k for k, v in extras.items() if not isinstance(v, dict)]
    if bad:
        raise ValueError(f"'{bad[0]}' must be a JSON object (the output of bench {bad[0]} --json)")
    return runs, extras["scale"], extras["anchors"]


def _target(hours: float, groups: int) -> dict:
    """The build to project: SideWalks-300's segments, frames and samples, scaled to ``hours``."""
    return {
        "hours": hours,
        "segments": max(1, round(hours * 3600 / SEGMENT_S)),
        "segment_s": round(SEGMENT_S, 2),
        "groups": groups,
        "frames": round(hours * 3600 * RATE_HZ),
        "samples": round(SIDEWALKS_SAMPLES * hours / SIDEWALKS_HOURS),
        "robots": SIDEWALKS_ROBOTS,
        "size": [1920, 1080],
        "rate_hz": RATE_HZ,
    }


def max_load_factor(items: int, bins: int) -> float:
    """The most loaded of ``bins`` bins over the mean when ``items`` are hashed into them uniformly:
    1 + sqrt(2 ln(bins) / (items / bins)) (the balls-into-bins maximum for items >> bins log bins),
    at most bins (every item in one bin) and 1 for one bin."""
    if bins <= 1 or items <= 0:
        return 1.0
    return min(float(bins), 1.0 + math.sqrt(2.0 * math.log(bins) * bins / items))


@dataclass(frozen=True)
class Load:
    """A stage at the target: its busy worker-seconds, its wall alone on the workers, the workers it
    occupies at once, and where its numbers came from."""

    kind: str
    tasks: int
    parallel: int
    work_s: float
    wall_s: float
    fixed_s: float
    per_hour_s: float
    source: str


def _measured_workers(runs: list[dict], stage: str) -> float:
    """Mean workers a distributed stage ran on in the e2e runs: min(cores, its tasks)."""
    return float(np.mean([min(r.get("cpu_count") or 1, r.get("stage_tasks", {}).get(stage, 1)) for r in runs]))


def _at_scale(scale: dict, anchors: dict, target: dict) -> tuple[dict[str, tuple[float, float, str]], list[str]]:
    """Stage -> (wall s, busy worker-s, source) measured at scale by bench scale's ``reductions``
    (scaled linearly in segments from the segments it ran) and bench anchors (its largest size, scaled
    linearly in samples), and notes on what was not used."""
    out: dict[str, tuple[float, float, str]] = {}
    notes: list[str] = []
    reductions = scale.get("reductions") or {}
    if reductions:
        at = int(scale.get("segments") or SIDEWALKS_SEGMENTS)
        factor = target["segments"] / at
        for name, secs in reductions.items():
            out[name] = (float(secs) * factor, float(secs) * factor, f"bench scale reductions at {at} segments")
    sizes = {int(float(n)): s for n, s in (anchors.get("ours_s") or {}).items()}
    if sizes:
        n = max(sizes)
        wall = float(sizes[n]) * target["samples"] / n
        cpu = float((anchors.get("ours_cpu_s") or {}).get(str(n), sizes[n])) * target["samples"] / n
        out["anchors"] = (wall, max(wall, cpu), f"bench anchors at {n} samples (wall; cpu as busy seconds)")
    else:
        notes.append("anchors: no bench anchors --n 2e7 given; its per-hour part extrapolated from e2e")
    return out, notes


def stage_loads(
    runs: list[dict], scale: dict, anchors: dict, target: dict, graph: dict[str, Node], workers: int
) -> tuple[dict[str, Load], dict[str, Fit], list[str]]:
    """Each stage's :class:`Load` on ``workers`` workers at ``target``, its :class:`Fit`, and notes."""
    fits = {s: fit_line([(_hours(r), float(r["stage_task_s"][s])) for r in runs]) for s in graph}
    measured, notes = _at_scale(scale, anchors, target)
    unknown = sorted(s for s in measured if s not in graph or graph[s].kind != "reduction")
    if unknown:
        notes.append(f"measured at scale but not reductions of the graph, ignored: {', '.join(unknown)}")
    loads: dict[str, Load] = {}
    for name, node in graph.items():
        fit = fits[name]
        variable_s = fit.per_hour_s * target["hours"]
        source = "e2e fit" if len(runs) > 1 else "one e2e size: line through 0"
        if node.kind == "reduction":
            if name in measured:
                wall_m, work_m, source = measured[name]
                source = f"fixed: e2e fit; the rest: {source}"
                wall, work = fit.fixed_s + wall_m, fit.fixed_s + work_m
            else:
                wall = work = fit.fixed_s + variable_s
            loads[name] = Load(node.kind, 1, 1, work, wall, fit.fixed_s, fit.per_hour_s, source)
            continue
        tasks = target["segments"] if node.kind == "per_source" else min(target["groups"], target["segments"])
        parallel = min(workers, tasks)
        warmup_s = fit.fixed_s / _measured_workers(runs, name)  # paid once by each worker of the stage
        longest_s = max(float(r.get("stage_max_task_s", {}).get(name, 0.0)) for r in runs)
        if node.kind == "per_source":
            spread_s = max(variable_s / parallel, longest_s)
        else:
            rounds = math.ceil(tasks / workers)
            spread_s = rounds * variable_s / tasks * max_load_factor(target["segments"], tasks)
        loads[name] = Load(
            node.kind,
            tasks,
            parallel,
            warmup_s * parallel + variable_s,
            warmup_s + spread_s,
            fit.fixed_s,
            fit.per_hour_s,
            source,
        )
    return loads, fits, notes


def simulate(loads: dict[str, Load], graph: dict[str, Node], workers: int) -> dict[str, tuple[float, float]]:
    """Stage -> (start s, end s) of a fluid schedule on ``workers`` workers: a stage is ready when
    every stage it waits for has ended; ready stages take free workers by priority (higher first,
    then product order), each up to ``work_s / wall_s`` at once (its width, stragglers included),
    and run at the workers they hold until their busy seconds are done."""
    left = {s: loads[s].work_s for s in graph}
    order = {s: i for i, s in enumerate(graph)}
    start: dict[str, float] = {}
    end: dict[str, float] = {}
    now = 0.0
    while len(end) < len(graph):
        ready = [s for s in graph if s not in end and all(d in end for d in graph[s].deps)]
        if not ready:
            raise ValueError("the stage graph has a cycle or a dependency outside the product")
        for s in ready:
            start.setdefault(s, now)
        done = [s for s in ready if left[s] <= 0.0 or loads[s].wall_s <= 0.0]
        for s in done:
            end[s] = now
        if done:
            continue
        free = float(workers)
        held: dict[str, float] = {}
        for s in sorted(ready, key=lambda s: (-graph[s].priority, order[s])):
            held[s] = min(loads[s].work_s / loads[s].wall_s, free)
            free -= held[s]
        running = {s: w for s, w in held.items() if w > 0}
        step = min(left[s] / w for s, w in running.items())
        now += step
        for s, w in running.items():
            left[s] -= w * step
            if left[s] <= 1e-9 * max(1.0, loads[s].work_s):
                left[s] = 0.0
                end[s] = now
    return {s: (start[s], end[s]) for s in graph}


def critical_path(wall_s: dict[str, float], graph: dict[str, Node]) -> tuple[list[str], float]:
    """The longest chain of stage wall seconds through the dependencies of ``graph`` (each stage
    starts when every stage it waits for has finished): (its stages, its seconds)."""
    finish: dict[str, float] = {}
    before: dict[str, str | None] = {}
    for name, node in graph.items():
        prev = max(node.deps, key=lambda d: finish[d], default=None)
        before[name] = prev
        finish[name] = (finish[prev] if prev else 0.0) + wall_s[name]
    last = max(finish, key=lambda s: finish[s])
    end_s = finish[last]
    path = []
    at: str | None = last
    while at is not None:
        path.append(at)
        at = before[at]
    return path[::-1], end_s


def _bottleneck(loads: dict[str, Load], path: list[str], work_bound: bool) -> tuple[str, str]:
    """(stage, one-line reason): with the work bound the larger, the stage with the most busy
    worker-seconds; else the critical-path stage with the most wall seconds."""
    if work_bound:
        stage = max(loads, key=lambda s: loads[s].work_s)
        share = loads[stage].work_s / sum(x.work_s for x in loads.values())
        return stage, f"work bound: {stage} is {share:.0%} of all busy worker-hours; more workers shorten the build"
    stage = max(path, key=lambda s: loads[s].wall_s)
    load, hours = loads[stage], loads[stage].wall_s / 3600
    if load.kind == "reduction":
        return stage, f"critical path: {stage} is one task of {hours:.2f} h that more workers do not shorten"
    return stage, f"critical path: {stage} takes {hours:.2f} h over its {load.parallel} workers ({load.tasks} tasks)"


def _schedule(
    runs: list[dict],
    scale: dict,
    anchors: dict,
    target: dict,
    graph: dict[str, Node],
    workers: int,
    seconds_per_task: float,
    price: float,
) -> tuple[dict, dict[str, Load], dict[str, tuple[float, float]], dict[str, Fit], list[str]]:
    """The build on ``workers`` workers: its summary, each stage's load and (start, end), fits, notes."""
    loads, fits, notes = stage_loads(runs, scale, anchors, target, graph, workers)
    times = simulate(loads, graph, workers)
    path, path_s = critical_path({s: x.wall_s for s, x in loads.items()}, graph)
    busy_s = sum(x.work_s for x in loads.values())
    work_s = busy_s / workers
    tasks = sum(x.tasks for x in loads.values())
    scheduler_s = tasks * seconds_per_task
    total_s = max(end for _, end in times.values()) + scheduler_s
    stage, reason = _bottleneck(loads, path, work_s > path_s)
    worker_h = workers * total_s / 3600
    summary = {
        "wall_s": total_s,
        "wall_h": total_s / 3600,
        "utilisation": busy_s / (workers * total_s),
        "busy_worker_hours": busy_s / 3600,
        "worker_hours": worker_h,
        "cost_usd": worker_h * price,
        "limited_by": "work bound" if work_s > path_s else "critical path",
        "bottleneck": stage,
        "bottleneck_reason": reason,
        "critical_path": path,
        "critical_path_s": path_s,
        "work_bound_s": work_s,
        "scheduler_s": scheduler_s,
        "tasks": tasks,
    }
    return summary, loads, times, fits, notes


def _rounded(value):
    """``value`` with floats rounded to 4 significant digits, recursively (JSON readability)."""
    if isinstance(value, float):
        return float(f"{value:.4g}")
    if isinstance(value, dict):
        return {k: _rounded(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_rounded(v) for v in value]
    return value


def project(
    measured: dict,
    hours: float = SIDEWALKS_HOURS,
    workers: int = 64,
    price: float = USD_PER_WORKER_HOUR,
    source: str = "given dict",
    groups: int | None = None,
    graph: dict[str, Node] | None = None,
) -> dict:
    """Project a build of ``hours`` hours of video on ``workers`` one-core workers at ``price`` USD per
    worker-hour with ``groups`` shard groups from ``measured`` (see the module docstring) over
    ``graph`` (default: the pretrain product's). Returns a JSON-ready dict: ``wall_h``,
    ``utilisation``, ``limited_by`` and ``bottleneck`` (+ ``bottleneck_reason``), ``stages`` (per
    stage: kind, tasks, parallel workers, ``task_s`` busy worker-seconds, ``wall_s`` alone on the
    workers, ``start_s``/``end_s`` in the schedule, ``fixed_s``/``per_hour_s`` and the measured
    points, ``source``, ``clamped``, ``scaling``), the critical path, ``sweep`` (8 to 256 workers),
    ``goal`` (issue #28's done-when), ``measured`` (provenance) and ``assumptions``.
    Raises ValueError when ``measured`` lacks what the model needs."""
    graph = stage_graph() if graph is None else graph
    groups = default_groups() if groups is None else groups
    runs, scale, anchors = _parts(measured, graph)
    target = _target(hours, groups)
    if "seconds_per_task" in scale:
        seconds_per_task, per_task_from = float(scale["seconds_per_task"]), "bench scale (seconds_per_task)"
    else:
        seconds_per_task = DEFAULT_SECONDS_PER_TASK
        per_task_from = f"default {DEFAULT_SECONDS_PER_TASK} s: dask's documented per-task overhead, no bench scale"
    plan = lambda n: _schedule(runs, scale, anchors, target, graph, n, seconds_per_task, price)  # noqa: E731
    run, loads, times, fits, notes = plan(workers)
    stages = {
        s: {
            "kind": x.kind,
            "tasks": x.tasks,
            "parallel": x.parallel,
            "task_s": x.work_s,
            "wall_s": x.wall_s,
            "start_s": times[s][0],
            "end_s": times[s][1],
            "fixed_s": x.fixed_s,
            "per_hour_s": x.per_hour_s,
            "measured_points_h_s": [list(p) for p in fits[s].points],
            "clamped": fits[s].clamped,
            "source": x.source,
            "on_critical_path": s in run["critical_path"],
            "scaling": SCALING.get(s, KIND_SCALING[x.kind]),
        }
        for s, x in loads.items()
    }
    # A list, not a dict keyed by worker count: it keeps its order in sorted-key JSON.
    keep = ("wall_h", "utilisation", "worker_hours", "cost_usd", "limited_by", "bottleneck")
    sweep = [
        {"workers": n} | {k: v for k, v in plan(n)[0].items() if k in keep} for n in sorted({*SWEEP_WORKERS, workers})
    ]
    at = {row["workers"]: row for row in sweep}
    goal_run = run if workers == GOAL_WORKERS else plan(GOAL_WORKERS)[0]
    inputs_measured = len(runs) > 1 and bool(scale.get("reductions")) and bool(anchors.get("ours_s"))
    wall_falls = at[2 * GOAL_WORKERS]["wall_h"] < at[GOAL_WORKERS]["wall_h"] if 2 * GOAL_WORKERS in at else None
    goal = {
        "workers": GOAL_WORKERS,
        "wall_h": [goal_run["wall_h"], GOAL_WALL_H],
        "utilisation": [goal_run["utilisation"], GOAL_UTILISATION],
        "wall_falls_64_to_128": wall_falls,
        "measured_inputs": inputs_measured,
        "met": goal_run["wall_h"] <= GOAL_WALL_H and goal_run["utilisation"] >= GOAL_UTILISATION and bool(wall_falls),
        "bounded_by": f"{goal_run['limited_by']}: {goal_run['bottleneck']}",
    }
    clamped = [f"{s}: {f.clamped}" for s, f in fits.items() if f.clamped]
    result = {
        **run,
        "workers": workers,
        "usd_per_worker_hour": price,
        "target": target,
        "stages": stages,
        "sweep": sweep,
        "goal": goal,
        "clamped": clamped,
        "measured": {
            "source": source,
            "sizes_h": [_hours(r) for r in runs],
            "sizes_minutes": [r.get("data", {}).get("video_minutes") for r in runs],
            "cpu_count": [r.get("cpu_count") for r in runs],
            "frames_built": [r["data"]["frames_built"] for r in runs],
            "build_s": [r.get("build_s") for r in runs],
            "load_avg_1min": [r.get("load_avg_1min") for r in runs],
            "scale_reductions": scale.get("reductions") or {},
            "scale_segments": scale.get("segments"),
            "seconds_per_task": seconds_per_task,
            "seconds_per_task_from": per_task_from,
        },
        "assumptions": [
            *notes,
            *(
                [
                    "one e2e size: fixed costs unknown, every stage linear in hours through 0 (fixed costs x the scale "
                    "factor: an upper bound); measure two sizes with bench e2e --sizes 1,4"
                ]
                if len(runs) == 1
                else []
            ),
            "one worker = one core; measured task seconds are core-seconds (bench e2e runs one worker per core)",
            "per-source and grouped stages: their fixed part is a per-worker warm-up, paid once by each of "
            "min(workers, tasks) workers; per-segment costs were measured on the sample set's 20-30 s segments "
            f"(SideWalks-300's are {SEGMENT_S:.1f} s: per-segment overheads are then under-counted by up to 1.35x)",
            f"grouped stages: {groups} groups, sources hashed into them; each round waits for the most loaded "
            "group (balls-into-bins maximum)",
            "reductions: one task each on one worker; a measurement at scale replaces its per-hour extrapolation",
            "stages are barriers (a stage waits for all of the ones before it; pessimistic where segments could "
            "pipeline); ready stages share the workers by the runner's priorities (fluid schedule)",
            "wall = the schedule's makespan + tasks x seconds_per_task (dispatch, serial)",
            f"cost: all {workers} workers paid for the whole wall at {price} USD per worker-hour; "
            "storage, network and the scheduler's node not included",
            "inputs already on local or fast network disk; reading 300 h of H.264 is not timed separately",
        ],
    }
    return _rounded(result)


def merge_measured(parts: list[dict]) -> dict:
    """One measured dict from several files' contents: every file's e2e runs together, and the first
    ``scale`` and ``anchors`` found (under those keys, or a file that is a bare ``bench scale`` or
    ``bench anchors`` output). Raises ValueError if a part is not an object, or if there are no e2e runs."""
    runs: list[dict] = []
    extras: dict[str, dict] = {}
    for part in parts:
        if not isinstance(part, dict):
            raise ValueError("measured results must be a JSON object")
        bare = "anchors" if "ours_s" in part else "scale" if "first_build" in part else None
        if bare is not None:
            extras.setdefault(bare, part)
            continue
        runs += _runs(part)
        for key in ("scale", "anchors"):
            if part.get(key) is not None:
                extras.setdefault(key, part[key])
    if not runs:
        raise ValueError("no bench e2e results among the files (bench e2e --sizes A,B --json)")
    return {"e2e": {"runs": runs}, **extras}


def load_measured(paths: str | Path | list[str | Path], graph: dict[str, Node] | None = None) -> dict:
    """The measured results in the JSON file(s) ``paths``, merged (:func:`merge_measured`) and checked
    for what :func:`project` needs. Raises ValueError naming the files when one cannot be read, is not
    JSON or lacks e2e results."""
    paths = [paths] if isinstance(paths, str | Path) else list(paths)
    try:
        measured = merge_measured([json.loads(Path(p).read_text(encoding="utf-8")) for p in paths])
        _parts(measured, stage_graph() if graph is None else graph)
    except (OSError, UnicodeDecodeError, json.JSONDecodeError, ValueError) as exc:
        raise ValueError(f"{', '.join(map(str, paths))}: not usable as bench plan measurements: {exc}") from exc
    return measured


def run_bench(
    hours: float = SIDEWALKS_HOURS,
    workers: int = 64,
    quick: bool = False,
    measured: str | Path | list[str | Path] | None = None,
    price: float = USD_PER_WORKER_HOUR,
    groups: int | None = None,
) -> dict:
    """:func:`project` from the file(s) ``measured`` or, without one, from ``bench e2e`` run now at
    two sizes of 1080p video (1 and 5 minutes; ``quick``: 1 and 2)."""
    if measured is not None:
        paths = [measured] if isinstance(measured, str | Path) else measured
        return project(load_measured(paths), hours, workers, price, ", ".join(map(str, paths)), groups)
    sizes = QUICK_SIZES_MINUTES if quick else SIZES_MINUTES
    label = ",".join(f"{m:g}" for m in sizes)
    return project(run_sizes(sizes), hours, workers, price, f"measured now (bench e2e --sizes {label})", groups)
