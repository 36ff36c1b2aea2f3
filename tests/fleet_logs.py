"""The sample's fleet logs ingested beside synthetic frames whose colour encodes their tick: the
input of the preference-pair tests (tests/pipeline/preferences/, tests/dags/test_context_stride.py).

``ingest_fleet_logs(sample_dir, frames_dir)`` ingests every fleet log the demo spec resolves under
``sample_dir`` and writes a frame for each of its ticks (``write_frames``) into ``frames_dir``; each
``Log`` carries its source, episodes, timelines and the generator's truth."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from fleetdata.pipeline.ingest.stage import ingest_log
from fleetdata.pipeline.sample_data.truth import load_true_poses
from fleetdata.schemas.registry import load_datasets, load_embodiments
from fleetdata.schemas.tables import IMAGE_HEIGHT, IMAGE_WIDTH
from tests.builds import sample_refs

DATASETS, EMBODIMENTS = load_datasets(), load_embodiments()
FLEET = DATASETS["fleet"]


def tick_jpeg(tick: int) -> bytes:
    """A 352x128 frame whose colour encodes its tick, so context order can be checked."""
    img = np.zeros((IMAGE_HEIGHT, IMAGE_WIDTH, 3), np.uint8)
    img[:, :, 2], img[:, :, 1] = (tick * 7) % 256, (tick // 16) * 8 % 256
    return cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()


def write_frames(frames_dir: Path, ep_id: str, ticks: np.ndarray) -> None:
    """The frames table of episode ``ep_id``: a ``tick_jpeg`` for each of ``ticks``."""
    frames_dir.mkdir(parents=True, exist_ok=True)
    pq.write_table(
        pa.table(
            {
                "episode_id": [ep_id] * len(ticks),
                "tick": pa.array(ticks, pa.int32()),
                "jpeg": [tick_jpeg(int(t)) for t in ticks],
            }
        ),
        frames_dir / f"{ep_id}.parquet",
        row_group_size=64,
    )


@dataclasses.dataclass
class Log:
    ref: object
    name: str
    episodes: list[dict]
    timelines: dict[str, pa.Table]
    truth: dict
    poses: object
    plans: pa.Table


def ingest_fleet_logs(sample_dir: Path, frames_dir: Path) -> list[Log]:
    """Every fleet log of the sample ingested, each tick's frame written to ``frames_dir``."""
    logs = []
    for ref in (r for r in sample_refs(sample_dir) if r.dataset == "fleet"):
        res = ingest_log(ref, DATASETS, EMBODIMENTS)
        name = Path(ref.source).name
        for ep_id, tl in res.timelines.items():
            write_frames(frames_dir, ep_id, tl.column("tick").to_numpy())
        logs.append(
            Log(
                ref,
                name,
                res.episodes.to_pylist(),
                res.timelines,
                json.loads((sample_dir / "truth" / f"{name}.json").read_text()),
                load_true_poses(sample_dir / "truth" / f"{name}.poses.parquet"),
                pq.read_table(sample_dir / "truth" / f"{name}.plans.parquet"),
            )
        )
    return logs
