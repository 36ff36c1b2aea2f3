"""The loaders users have today, rebuilt on our data for a like-for-like benchmark.

- GNM/ViNT style (``vint_dataset.py``): one JPEG file per frame, ``<root>/<episode>/<tick>.jpg``;
  each sample opens, reads and decodes its 11 context frames.
- LeRobot style: one H.264 MP4 per episode (``<root>/<episode>.mp4``, PyAV/libx264, yuv420p,
  LeRobot's encoding defaults g=2 and crf=30, pts = tick at 1/20 s); each sample opens the video,
  seeks to the keyframe before tick t-10·s and decodes forward to t (like LeRobot's
  ``decode_video_frames`` with the pyav backend).

The context frames are ticks t-10·s, …, t with s the sample's ``context_stride``, as in ours.

Both are map-style datasets yielding the same sample fields as ours (``obs`` uint8
[11, 3, 128, 352] RGB, ``traj``, ``traj_m``, ``vo``, ``goal``, ids); labels are held in memory
(neither tool's label handling is what is being compared).
"""

from __future__ import annotations

from fractions import Fraction
from pathlib import Path

import av
import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch
from torch.utils.data import Dataset

from fleetdata.schemas.tables import CONTEXT_TICKS, HORIZON_WAYPOINTS, TICK_HZ


def context_ticks(t: int, stride: int) -> range:
    """The 11 context ticks of target tick ``t``, ``stride`` ticks apart, ascending."""
    return range(t - CONTEXT_TICKS * stride, t + 1, stride)


def _decode_rgb(jpeg: bytes, where: str) -> np.ndarray:
    """The (H, W, 3) RGB pixels of one JPEG; ValueError naming ``where`` when it does not decode."""
    rgb = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR_RGB)
    if rgb is None:
        raise ValueError(f"{where}: not a decodable JPEG")
    return rgb


def complete_targets(frames: pa.Table, samples: pa.Table) -> pa.Table:
    """The samples whose 11 context frames all exist (what the shards keep, but for the rare target
    at a context stride above 1 that lacks only a frame between two)."""
    have = set(frames.column("tick").to_pylist())
    ok = [
        all(k in have for k in context_ticks(t, s))
        for t, s in zip(samples.column("tick").to_pylist(), samples.column("context_stride").to_pylist())
    ]
    return samples.filter(pa.array(ok, pa.bool_()))


class _Labels:
    """Per-sample labels of a samples table, as arrays (in memory)."""

    def __init__(self, samples: pa.Table):
        self.episode = samples.column("episode_id").to_pylist()
        self.tick = samples.column("tick").to_numpy()
        self.stride = samples.column("context_stride").to_numpy()

        def vec(name, shape):
            return samples.column(name).combine_chunks().flatten().to_numpy().reshape(-1, *shape)

        self.traj = vec("traj_norm", (HORIZON_WAYPOINTS, 3))
        self.traj_m = vec("traj_m", (HORIZON_WAYPOINTS, 3))
        self.vo = vec("vo", (CONTEXT_TICKS, 3))
        self.goal = vec("goal_xy_m", (2,))
        self.dataset_id = samples.column("dataset_id").to_numpy().astype(np.int64)
        self.embodiment_id = samples.column("embodiment_id").to_numpy().astype(np.int64)

    def __len__(self) -> int:
        return len(self.tick)

    def sample(self, i: int, obs: np.ndarray) -> dict:
        return {
            "obs": torch.from_numpy(obs),
            "traj": torch.from_numpy(self.traj[i].copy()),
            "traj_m": torch.from_numpy(self.traj_m[i].copy()),
            "vo": torch.from_numpy(self.vo[i].copy()),
            "goal": torch.from_numpy(self.goal[i].copy()),
            "dataset_id": int(self.dataset_id[i]),
            "embodiment_id": int(self.embodiment_id[i]),
            "tick": int(self.tick[i]),
            "episode_id": self.episode[i],
        }


def write_gnm_layout(frames: dict[str, pa.Table], root: Path) -> None:
    for ep, table in frames.items():
        (root / ep).mkdir(parents=True, exist_ok=True)
        for tick, jpeg in zip(table.column("tick").to_pylist(), table.column("jpeg").to_pylist()):
            (root / ep / f"{tick}.jpg").write_bytes(jpeg)


class _BaselineDataset(Dataset):
    """Map-style dataset over a baseline layout in ``root`` with the labels of ``samples``."""

    def __init__(self, root: Path, samples: pa.Table):
        self.root, self.labels = Path(root), _Labels(samples)

    def __len__(self) -> int:
        return len(self.labels)


class GnmStyleDataset(_BaselineDataset):
    """11 file reads and JPEG decodes per sample."""

    def __getitem__(self, i: int) -> dict:
        ep, t = self.labels.episode[i], int(self.labels.tick[i])
        frames = []
        for tick in context_ticks(t, int(self.labels.stride[i])):
            path = self.root / ep / f"{tick}.jpg"
            with open(path, "rb") as f:
                img = _decode_rgb(f.read(), str(path))
            frames.append(img.transpose(2, 0, 1))
        return self.labels.sample(i, np.stack(frames))


def write_lerobot_layout(frames: dict[str, pa.Table], root: Path, gop: int = 2, crf: int = 30) -> None:
    root.mkdir(parents=True, exist_ok=True)
    for ep, table in frames.items():
        with av.open(str(root / f"{ep}.mp4"), "w") as out:
            stream = out.add_stream("libx264", rate=TICK_HZ, options={"g": str(gop), "crf": str(crf)})
            stream.width, stream.height, stream.pix_fmt = 352, 128, "yuv420p"
            stream.time_base = Fraction(1, TICK_HZ)
            for tick, jpeg in zip(table.column("tick").to_pylist(), table.column("jpeg").to_pylist()):
                rgb = _decode_rgb(jpeg, f"episode {ep} tick {tick}")
                frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
                frame.pts, frame.time_base = tick, Fraction(1, TICK_HZ)
                out.mux(stream.encode(frame))
            out.mux(stream.encode(None))


class LeRobotStyleDataset(_BaselineDataset):
    """Per sample: open the episode's MP4, seek, decode the 11 context frames."""

    def __getitem__(self, i: int) -> dict:
        ep, t = self.labels.episode[i], int(self.labels.tick[i])
        ticks = context_ticks(t, int(self.labels.stride[i]))
        first = ticks[0]
        frames: dict[int, np.ndarray] = {}
        with av.open(str(self.root / f"{ep}.mp4")) as container:
            stream = container.streams.video[0]
            assert stream.time_base is not None  # a decoded MP4 stream has one
            container.seek(int(Fraction(first, TICK_HZ) / stream.time_base), stream=stream, backward=True)
            for frame in container.decode(stream):
                tick = round(frame.time * TICK_HZ)
                if tick in ticks:
                    frames[tick] = frame.to_ndarray(format="rgb24").transpose(2, 0, 1)
                if tick >= t:
                    break
        return self.labels.sample(i, np.stack([frames[k] for k in ticks]))


def read_tables(folder: Path) -> dict[str, pa.Table]:
    """``<episode_id>.parquet`` tables of a folder, by episode id."""
    return {p.stem: pq.read_table(p) for p in sorted(Path(folder).glob("*.parquet"))}
