"""Synthetic samples tables for the anchors stage's tests (tests/anchors/): ``samples_table`` is a
table of the SAMPLES schema whose ``traj_norm`` are synthetic trajectories, the columns the stage
does not read placeholders."""

from __future__ import annotations

import numpy as np
import pyarrow as pa

from fleetdata.pipeline.sample_data.synthetic_trajectories import synthetic_trajectories
from fleetdata.schemas import tables
from fleetdata.schemas.registry import packaged_registry

REGISTRY = packaged_registry()


def _default(field: pa.Field, n: int) -> pa.Array:
    """A column of n placeholder values of the field's type (the stage does not read them)."""
    t = field.type
    if pa.types.is_fixed_size_list(t):
        return pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(n * t.list_size, np.float32)), t.list_size)
    if pa.types.is_string(t):
        return pa.array(["train"] * n, t)
    if pa.types.is_boolean(t):
        return pa.array(np.zeros(n, bool))
    return pa.array(np.zeros(n), pa.float64()).cast(t)


def samples_table(episode_id: str, n: int, seed: int, scale_m: float) -> pa.Table:
    """A samples table (schemas.tables.SAMPLES) of n rows with synthetic traj_norm; ``scale_m`` 6.0
    makes them SCAND Jackal's, 2.5 SACSoN's."""
    traj = synthetic_trajectories(n, seed, dtype=np.float32).reshape(n, 60)
    ds = {6.0: REGISTRY.datasets["scand_jackal"].id, 2.5: REGISTRY.datasets["sacson"].id}[scale_m]
    given = {
        "episode_id": pa.array([episode_id] * n, pa.string()),
        "tick": pa.array(np.arange(n, dtype=np.int32) * 3),
        "dataset_id": pa.array(np.full(n, ds, np.int16)),
        "traj_norm": pa.FixedSizeListArray.from_arrays(pa.array(traj.ravel()), traj.shape[1]),
        "scale_m": pa.array(np.full(n, scale_m, np.float32)),
    }
    schema = tables.SAMPLES
    return pa.Table.from_arrays([given[f.name] if f.name in given else _default(f, n) for f in schema], schema=schema)
