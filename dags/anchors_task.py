"""The anchors reduction's task function, apart from :mod:`fleetdata.dags.stages`: it runs in its
worker's own thread (``StageDef.on_worker``: it sends per-block passes to the cluster), and this
module loads only the anchors' libraries there, not every stage's. Signature as there; the
normalize task reads :func:`labelled_entries` too."""

from __future__ import annotations

from pathlib import Path

from fleetdata.anchors.stage import run_anchors
from fleetdata.dags.tasks import Artefact, TaskOutput, TaskResult
from fleetdata.schemas.registry import Registry


def labelled_entries(upstream: list[TaskResult]) -> list[dict]:
    """Every episode the succeeded upstream tasks labelled: episode_id, dataset, rows, split."""
    return [e for r in upstream if r.ok for e in r.payload["labelled"]]


def anchors_task(
    root: Path, registry: Registry, *, upstream: list[TaskResult], anchors: dict | None = None
) -> TaskOutput:
    """The anchors of the train episodes' samples, and every labelled episode's nearest anchor
    (:mod:`fleetdata.anchors.stage`)."""
    opts = {k: v for k, v in (anchors or {}).items() if k in ("k", "seed", "sample_size")}
    by_split: dict[str, list[str]] = {}
    for e in labelled_entries(upstream):
        by_split.setdefault(e["split"], []).append(e["episode_id"])
    result = run_anchors(root, by_split, registry, **opts)
    if result is None:
        return TaskOutput([], {"anchors_sha256": None, "scales_m": {}})
    return TaskOutput(
        [Artefact(*w) for w in result.written],
        {
            "anchors_sha256": result.anchors_sha256,
            "scales_m": result.scales_m,
            "k": result.k,
            "fitted_on": result.fitted_on,
        },
    )
