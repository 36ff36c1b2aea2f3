"""The stage graphs per product, declared as data, and their expansion into tasks.

A :class:`StageDef` is either per source (one task per log, depending on the same log's tasks of
the per-source stages it ``needs``, by default the previous one), grouped (one task per group of
sources, :func:`fleetdata.schemas.layout.shard_group`, depending on its sources' tasks of the
stages it names; keyed also by the content of those inputs) or a reduction over the whole
build (one task depending on every task of the stages it names; keyed also by the content of every
input, see :mod:`fleetdata.dags.tasks`). A per-source stage may also read a reduction's result
(``uses``): its key then takes only the part of that result it depends on (``keyed_by``), so a
reduction that changes for other datasets does not re-run it. Products pick the stages and the datasets they take:

- ``pretrain``: every source in the spec (the pretraining mixture);
- ``fleet_sft``: fleet logs only (fine-tuning set);
- ``preferences``: fleet logs that record control mode (intervention pairs).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from fleetdata.anchors.stage import STAGE_VERSION as ANCHORS_VERSION
from fleetdata.dags import stages as st
from fleetdata.dags.anchors_task import anchors_task
from fleetdata.dags.tasks import Task, TaskResult
from fleetdata.pipeline.ingest.stage import MERGE_VERSION
from fleetdata.pipeline.ingest.stage import STAGE_VERSION as INGEST_VERSION
from fleetdata.pipeline.labels.stage import STAGE_VERSION as LABELS_VERSION
from fleetdata.pipeline.normalize import STAGE_VERSION as NORMALIZE_VERSION
from fleetdata.pipeline.preferences.stage import STAGE_VERSION as PREFERENCES_VERSION
from fleetdata.pipeline.report.partials import STAGE_VERSION as PARTS_VERSION
from fleetdata.pipeline.report.stage import STAGE_VERSION as REPORT_VERSION
from fleetdata.pipeline.shards.stage import STAGE_VERSION as SHARDS_VERSION
from fleetdata.pipeline.video.stage import STAGE_VERSION as VIDEO_VERSION
from fleetdata.schemas.layout import NORMALIZATION, group_name, shard_group
from fleetdata.schemas.registry import Registry
from fleetdata.schemas.sources import SourceRef


@dataclass(frozen=True)
class StageDef:
    name: str
    version: str
    fn: Callable
    per_source: bool
    after: tuple[str, ...] = ()  # reductions: the stages whose tasks they reduce
    params_key: tuple[str, ...] = ()  # which spec.params sections the stage takes
    uses: str | None = None  # per-source and grouped stages: a reduction whose result they read
    # The part of that result they depend on, given a per-source task's source (a SourceRef) or a
    # group's sources (a list of them); set with ``uses``.
    keyed_by: Callable[[dict, Any], str] | None = None
    # Grouped stages: the number of groups, from the stage's params (one task per non-empty group).
    group_count: Callable[[dict], int] | None = None
    takes_build: bool = False  # gets the build's identity (name, product, params) as ``build=``
    needs: tuple[str, ...] | None = None  # per-source: the same log's stages it reads (None: the previous one)
    priority: int | None = None  # among ready tasks, higher runs first (None: its position in the product)
    # Reductions: stages besides ``after`` whose artefacts they read (a per-source task reads its
    # own source's earlier tasks'); and their own earlier outputs read when present. Builds on
    # object stores fetch exactly these for the task.
    reads: tuple[str, ...] = ()
    previous: tuple[str, ...] = ()
    fetch_kinds: tuple[str, ...] | None = None  # reductions on object stores: fetch only these artefact kinds
    # Runs in its worker's thread, not a task process (dags.task_process): it sends tasks of its
    # own to the cluster (the anchors' per-block passes).
    on_worker: bool = False


STAGES: dict[str, StageDef] = {
    s.name: s
    for s in (
        StageDef("ingest", INGEST_VERSION, st.ingest_task, True, params_key=("timeline", "split")),
        StageDef(
            "episodes", MERGE_VERSION, st.merge_episodes_task, False, after=("ingest",), fetch_kinds=("episodes",)
        ),
        # The long video tasks yield to every other ready task: the cheap stages and reductions that
        # run beside them then never wait for the whole video to finish.
        StageDef("video", VIDEO_VERSION, st.video_task, True, params_key=("video",), priority=-1),
        # Labels come from poses only: they need the ingest, not the video, so they run beside it.
        StageDef("labels", LABELS_VERSION, st.labels_task, True, params_key=("labels",), needs=("ingest",)),
        # Scales once computed stay frozen: the task reads its previous normalization.json.
        StageDef(
            "normalize", NORMALIZE_VERSION, st.normalize_task, False, after=("labels",), previous=(NORMALIZATION,)
        ),
        StageDef("samples", NORMALIZE_VERSION, st.samples_task, True, uses="normalize", keyed_by=st.scale_key),
        StageDef(
            "anchors",
            ANCHORS_VERSION,
            anchors_task,
            False,
            after=("samples",),
            params_key=("anchors",),
            on_worker=True,
        ),
        # One task per shard group, reading only its sources' frames and samples and the anchors.
        StageDef(
            "shard_groups",
            SHARDS_VERSION,
            st.shard_group_task,
            False,
            after=("video", "samples"),
            params_key=("shards",),
            uses="anchors",
            keyed_by=st.shard_anchors_key,
            group_count=st.shard_group_count,
            fetch_kinds=("frames", "samples", "npy"),
        ),
        StageDef(
            "shards", SHARDS_VERSION, st.shards_task, False, after=("shard_groups",), fetch_kinds=("shard_index",)
        ),
        StageDef(
            "preferences",
            PREFERENCES_VERSION,
            st.preferences_task,
            True,
            params_key=("preferences",),
            uses="anchors",
            keyed_by=st.anchors_key,
            needs=("samples", "video"),
        ),
        # The report's statistics per source, so the report merges partials instead of reading frames.
        StageDef(
            "report_parts",
            PARTS_VERSION,
            st.report_parts_task,
            True,
            params_key=("labels",),
            needs=("ingest", "video", "samples"),
        ),
        StageDef(
            "quarantine",
            MERGE_VERSION,
            st.merge_quarantine_task,
            False,
            after=("ingest", "video", "labels", "samples", "shard_groups", "preferences", "report_parts"),
            fetch_kinds=("quarantine",),
        ),
        StageDef(
            "report",
            REPORT_VERSION,
            st.report_task,
            False,
            after=("episodes", "anchors", "shards", "preferences", "quarantine", "report_parts"),
            reads=("normalize",),  # scales
            # Partials and small tables only: no timeline, sample, frame or per-sample assignment file.
            fetch_kinds=(
                "report_part",
                "episodes",
                "quarantine",
                "json",
                "npy",
                "anchor_usage",
                "preference_pairs",
                "interventions",
            ),
            takes_build=True,
        ),
    )
}


@dataclass(frozen=True)
class Product:
    name: str
    stages: tuple[str, ...]
    datasets: tuple[str, ...] | None  # None: every dataset in the spec


# The report's partials run beside the anchors: stages after a reduction they do not use would
# otherwise wait for it (the runner expands a stage that uses one only once it is done).
_SAMPLES = ("ingest", "episodes", "video", "labels", "normalize", "samples", "report_parts", "anchors")
PRODUCTS: dict[str, Product] = {
    p.name: p
    for p in (
        Product("pretrain", (*_SAMPLES, "shard_groups", "shards", "preferences", "quarantine", "report"), None),
        Product("fleet_sft", (*_SAMPLES, "shard_groups", "shards", "quarantine", "report"), ("fleet",)),
        Product("preferences", (*_SAMPLES, "preferences", "quarantine", "report"), ("fleet",)),
    )
}


class GraphBuilder:
    """Expands a product stage by stage; a stage that ``uses`` a reduction is expanded once that
    reduction's result is known (the runner waits for it), so keys can depend on it."""

    def __init__(
        self,
        product: Product,
        refs: list[SourceRef],
        fingerprints: list[str],
        params: dict,
        registry: Registry,
        build_name: str = "",
        stages: dict[str, StageDef] | None = None,
    ):
        self.stages = STAGES if stages is None else stages
        self.product = product
        self.registry = registry
        self.build_name = build_name
        self.sources = [
            (r, f) for r, f in zip(refs, fingerprints) if product.datasets is None or r.dataset in product.datasets
        ]
        self.params = params
        self.by_stage: dict[str, list[Task]] = {}
        self._per_source: list[dict[str, Task]] = [{} for _ in self.sources]  # source -> stage -> its task
        self._last: str | None = None  # the latest per-source stage expanded

    def tasks_for(self, name: str, results: dict[str, TaskResult]) -> list[Task]:
        """The tasks of stage ``name``; ``results`` must hold the result of a reduction it uses."""
        stage = self.stages[name]
        params = {k: self.params[k] for k in stage.params_key if k in self.params}
        if stage.takes_build:
            from fleetdata.dags.manifest import build_identity  # manifest.py imports this module

            params["build"] = build_identity(self.build_name, self.product, self.params)
        if stage.group_count is not None:
            tasks = self._group_tasks(stage, params, results)
        elif not stage.per_source:
            deps = tuple(t.key for s in stage.after for t in self.by_stage.get(s, []))
            reads = tuple(t.key for s in stage.reads if s not in stage.after for t in self.by_stage.get(s, []))
            tasks = [
                Task(
                    stage.name,
                    stage.version,
                    self.product.name,
                    stage.fn,
                    (self.registry,),
                    params,
                    deps=deps,
                    tolerates_failed_upstream=True,
                    content_keyed=True,
                    reads=reads,
                    previous=stage.previous,
                    fetch_kinds=stage.fetch_kinds,
                    on_worker=stage.on_worker,
                )
            ]
        else:
            used = self.by_stage[stage.uses][0] if stage.uses else None
            used_result = results.get(used.key) if used else None
            tasks = []
            needs = stage.needs if stage.needs is not None else ((self._last,) if self._last else ())
            missing = [n for n in needs if n not in self.by_stage]
            if missing:
                raise ValueError(f"stage {name!r} needs {', '.join(missing)}, which the product does not run first")
            for i, (ref, fp) in enumerate(self.sources):
                if used is not None:
                    assert stage.keyed_by is not None  # set with uses
                    part = stage.keyed_by(used_result.payload, ref) if used_result and used_result.ok else "failed"
                    fp = f"{fp}:{part}"
                deps = tuple(self._per_source[i][n].key for n in needs)
                task = Task(
                    stage.name,
                    stage.version,
                    f"{ref.dataset}:{ref.source}",
                    stage.fn,
                    (ref, self.registry),
                    params,
                    fingerprint=fp,
                    deps=deps,
                    unkeyed_deps=(used.key,) if used else (),
                    reads=tuple(t.key for t in self._per_source[i].values() if t.key not in deps),
                    previous=stage.previous,
                    on_worker=stage.on_worker,
                )
                self._per_source[i][name] = task
                tasks.append(task)
            self._last = name
        self.by_stage[name] = tasks
        return tasks

    def _group_tasks(self, stage: StageDef, params: dict, results: dict[str, TaskResult]) -> list[Task]:
        """One task per non-empty group of sources, in group order; its deps are its sources'
        tasks of ``stage.after``, in source order."""
        assert stage.group_count is not None  # a grouped stage
        n = stage.group_count(params)
        members: dict[int, list[int]] = {}
        for i, (ref, _) in enumerate(self.sources):
            members.setdefault(shard_group(ref.dataset, ref.source, n), []).append(i)
        used = self.by_stage[stage.uses][0] if stage.uses else None
        used_result = results.get(used.key) if used else None
        tasks = []
        for group, idx in sorted(members.items()):
            refs = [self.sources[i][0] for i in idx]
            part = ""
            if used is not None:
                assert stage.keyed_by is not None  # set with uses
                part = stage.keyed_by(used_result.payload, refs) if used_result and used_result.ok else "failed"
            deps = tuple(self._per_source[i][s].key for i in idx for s in stage.after if s in self._per_source[i])
            tasks.append(
                Task(
                    stage.name,
                    stage.version,
                    f"group {group_name(group)}",
                    stage.fn,
                    (group, tuple(refs), self.registry),
                    params,
                    fingerprint=part,
                    deps=deps,
                    unkeyed_deps=(used.key,) if used else (),
                    tolerates_failed_upstream=True,
                    content_keyed=True,
                    fetch_kinds=stage.fetch_kinds,
                    on_worker=stage.on_worker,
                )
            )
        return tasks
