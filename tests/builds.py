"""How a test writes a build spec: the demo spec (``dags/specs/demo.yaml``) re-rooted and overridden.

``write_spec(folder, root=..., only=..., sources=..., extra_sources=..., params=..., name=..., **top)``
writes ``folder/<name>.yaml`` and returns its path. Its sources are ``sources`` if given, else the
demo spec's (those of the datasets in ``only``, if given) under ``root``; ``extra_sources`` follow.
Its params are the demo spec's deep-merged with ``params``; other top-level keys (``registry``,
``datasets``, ``embodiments``) are written as given. ``source(dataset, root, **fields)`` is one
source entry; ``sample_refs(root)`` the :class:`SourceRef` list the demo spec resolves under a
sample-data folder, ``source_ref(root, rel)`` one of them.
The ``tiny_build`` fixture (tests/conftest.py) writes such a spec and runs the build.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import yaml

from fleetdata.dags.spec import load_spec, resolve_sources
from fleetdata.schemas.sources import SourceRef
from tests.repo_packages import REPO

DEMO_SPEC = REPO / "dags/specs/demo.yaml"
_DEMO = yaml.safe_load(DEMO_SPEC.read_text())
# params: every episode in train (one log is then enough for anchors, fitted scales, train shards)
ALL_TRAIN = {"split": {"seed": 0, "val": 0.0, "test": 0.0, "eval": 0.0}}
# ... and 8 anchors: K=64 constrained anchors over the near-identical samples of a few (copied) logs take minutes
ALL_TRAIN_K8 = {**ALL_TRAIN, "anchors": {"k": 8}}


def source(dataset: str, root: str | Path, **fields: object) -> dict:
    """The demo spec's source entry of ``dataset`` (a dataset it lacks: ``dataset`` alone) under
    ``root``, with ``fields`` set (``glob``, ``robot_instance``, ``split``, ...)."""
    demo = next((s for s in _DEMO["sources"] if s["dataset"] == dataset), {"dataset": dataset})
    return {**demo, "root": str(root), **fields}


def _merged(base: dict, overrides: dict) -> dict:
    """``base`` with ``overrides`` merged in, mapping by mapping (a non-mapping value replaces)."""
    out = dict(base)
    for key, value in overrides.items():
        both = isinstance(value, dict) and isinstance(out.get(key), dict)
        out[key] = _merged(out[key], value) if both else value
    return out


def write_spec(
    folder: Path,
    *,
    root: str | Path | None = None,
    only: Iterable[str] | None = None,
    sources: list[dict] | None = None,
    extra_sources: Iterable[dict] = (),
    params: dict | None = None,
    name: str = "t",
    **top_level: object,
) -> Path:
    """Write the spec ``folder/<name>.yaml`` (see the module docstring) and return its path."""
    if sources is None:
        keep = None if only is None else set(only)
        demo = [s for s in _DEMO["sources"] if keep is None or s["dataset"] in keep]
        sources = [s if root is None else dict(s, root=str(root)) for s in demo]
    spec = {"name": name, "sources": [*sources, *extra_sources], "params": _merged(_DEMO["params"], params or {})}
    path = Path(folder) / f"{name}.yaml"
    path.write_text(yaml.safe_dump({**spec, **top_level}, sort_keys=False))
    return path


def sample_refs(root: str | Path) -> list[SourceRef]:
    """Every source the demo spec resolves under ``root``, a sample-data folder, as a build does."""
    return resolve_sources(load_spec(DEMO_SPEC, root))


def source_ref(root: str | Path, rel: str) -> SourceRef:
    """The source the demo spec resolves for the log ``rel`` (its identity) under ``root``."""
    return next(r for r in sample_refs(root) if r.source == rel)
