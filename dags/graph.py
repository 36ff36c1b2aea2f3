"""The stage graphs per product, declared as data, and their expansion into tasks.

A :class:`StageDef` is either per source (one task per log, chained on the same log's earlier
per-source stages) or a reduction over the whole build (one task depending on every task of the
stages it names). Products pick the stages and which datasets they take:

- ``pretrain``: every source in the spec (the pretraining mixture);
- ``fleet_sft``: fleet logs only (fine-tuning set);
- ``preferences``: fleet logs that record control mode (intervention pairs).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from dags.stages import ingest_task, merge_ingest_task
from dags.tasks import Task
from pipeline.ingest.stage import STAGE_VERSION as INGEST_VERSION
from pipeline.ingest.stage import SourceRef


@dataclass(frozen=True)
class StageDef:
    name: str
    version: str
    fn: Callable
    per_source: bool
    after: tuple[str, ...] = ()
    params_key: tuple[str, ...] = ()  # which spec.params sections the stage takes


STAGES: dict[str, StageDef] = {s.name: s for s in (
    StageDef("ingest", INGEST_VERSION, ingest_task, True, params_key=("timeline", "split")),
    StageDef("ingest_merge", "1", merge_ingest_task, False, after=("ingest",)),
)}


@dataclass(frozen=True)
class Product:
    name: str
    stages: tuple[str, ...]
    datasets: tuple[str, ...] | None  # None: every dataset in the spec


PRODUCTS: dict[str, Product] = {p.name: p for p in (
    Product("pretrain", ("ingest", "ingest_merge"), None),
    Product("fleet_sft", ("ingest", "ingest_merge"), ("fleet",)),
    Product("preferences", ("ingest", "ingest_merge"), ("fleet",)),
)}


def expand(product: Product, refs: list[SourceRef], fingerprints: list[str], params: dict) -> list[Task]:
    """Tasks in topological order. Keys depend on content, parameters and upstream keys only."""
    chosen = [(r, f) for r, f in zip(refs, fingerprints) if product.datasets is None or r.dataset in product.datasets]
    tasks: list[Task] = []
    by_stage: dict[str, list[Task]] = {}
    last_per_source: dict[int, Task] = {}
    for name in product.stages:
        stage = STAGES[name]
        stage_params = {k: params[k] for k in stage.params_key if k in params}
        if stage.per_source:
            for i, (ref, fp) in enumerate(chosen):
                prev = last_per_source.get(i)
                task = Task(stage.name, stage.version, f"{ref.dataset}:{ref.source}", stage.fn, (ref,), stage_params,
                            fingerprint=fp, deps=(prev.key,) if prev else ())
                last_per_source[i] = task
                by_stage.setdefault(name, []).append(task)
                tasks.append(task)
        else:
            deps = tuple(t.key for s in stage.after for t in by_stage.get(s, []))
            task = Task(stage.name, stage.version, product.name, stage.fn, (), stage_params, deps=deps,
                        tolerates_failed_upstream=True)
            by_stage[name] = [task]
            tasks.append(task)
    return tasks
