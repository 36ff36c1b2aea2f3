"""Example training loop: a tiny policy fed from shards, reporting how long the loop waited for data.

    python -m loaders.examples.train_tiny --build build/demo [--steps 300] [--workers 4] [--json]

``TinyPolicy`` (two convolutions over the 11 stacked frames, 4x subsampled -> 20 normalised
waypoints, MSE on ``traj``) is fed through :class:`fleetdata.loaders.ResumableLoader`: DataLoader workers with prefetch,
pinned memory on a GPU, and packed transport, so windows are cut on the training device. The
report gives steps, samples/s and ``data_wait_share``, the share of the loop's wall time spent
waiting for the next batch (near 0: the loader keeps up; near 1: the model waits for data).
Without ``--build`` a small synthetic build is made in a temporary folder.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import torch
from torch import nn

from fleetdata.loaders import ResumableLoader, ShardStream, StreamConfig
from fleetdata.pipeline.sample_data.synthetic_shards import synthetic_episodes, write_synthetic
from fleetdata.pipeline.shards.stage import write_shards


@dataclass(frozen=True)
class TrainConfig:
    build: str | None = None  # a folder with parquet/<split>/ or wds/<split>/ (or an fsspec URL)
    split: str = "train"
    fmt: str | None = None  # 'wds' or 'parquet'; None prefers wds
    steps: int = 300
    batch_size: int = 32
    workers: int = 2
    prefetch: int = 4  # batches per worker
    device: str = "auto"
    lr: float = 1e-3
    seed: int = 0


class TinyPolicy(nn.Module):
    """uint8 obs [B, 11, 3, 128, 352] -> normalised trajectory [B, 20, 3]. Deliberately small (it
    sees every 4th pixel): the example is about feeding a model, not about the model."""

    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv2d(33, 32, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1),
            nn.ReLU(),
            nn.AdaptiveAvgPool2d(1),
            nn.Flatten(),
            nn.Linear(64, 60),
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs[..., ::4, ::4].flatten(1, 2).float() / 255).view(-1, 20, 3)


def _forever(loader: ResumableLoader) -> Iterator[dict]:
    while True:
        yield from loader


def train(cfg: TrainConfig, build: str) -> dict:
    device = torch.device(("cuda" if torch.cuda.is_available() else "cpu") if cfg.device == "auto" else cfg.device)
    torch.manual_seed(cfg.seed)
    stream = ShardStream(build, cfg.split, fmt=cfg.fmt, config=StreamConfig(seed=cfg.seed))
    extra = {"prefetch_factor": cfg.prefetch} if cfg.workers > 0 else {}
    loader = ResumableLoader(
        stream, cfg.batch_size, num_workers=cfg.workers, device=device, pin_memory=device.type == "cuda", **extra
    )
    model = TinyPolicy().to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    batches = _forever(loader)
    next(batches)  # worker start-up is not a steady-state wait
    waited, samples, loss = 0.0, 0, float("nan")
    start = time.perf_counter()
    for _ in range(cfg.steps):
        t0 = time.perf_counter()
        batch = next(batches)
        waited += time.perf_counter() - t0
        pred = model(batch["obs"])
        mse = nn.functional.mse_loss(pred, batch["traj"])
        opt.zero_grad(set_to_none=True)
        mse.backward()
        opt.step()
        loss = mse.item()  # waits for the step, so the timing is honest on a GPU
        samples += len(batch["tick"])
    seconds = time.perf_counter() - start
    return {
        "steps": cfg.steps,
        "samples": samples,
        "seconds": round(seconds, 3),
        "samples_per_s": round(samples / seconds, 1),
        "data_wait_share": round(waited / seconds, 4),
        "final_loss": loss,
        "device": str(device),
        "epoch": loader.epoch,
        "config": asdict(cfg),
    }


def _synthetic_build(root: Path, seed: int) -> str:
    src = write_synthetic(root / "src", synthetic_episodes(4, 400, seed), seed)
    write_shards(src / "frames", src / "samples", root, "train")
    return str(root)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="train_tiny", description=__doc__.splitlines()[0])
    p.add_argument("--build", help="folder with parquet/ or wds/ shards (default: a synthetic one)")
    p.add_argument("--split", default="train")
    p.add_argument("--format", dest="fmt", choices=["wds", "parquet"])
    for name, default in (("steps", 300), ("batch-size", 32), ("workers", 2), ("prefetch", 4), ("seed", 0)):
        p.add_argument(f"--{name}", type=int, default=default)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--device", default="auto", help="auto (cuda if present), cpu, cuda, cuda:1, ...")
    p.add_argument("--json", action="store_true", help="print the report as one JSON line")
    args = p.parse_args(argv)
    cfg = TrainConfig(
        args.build,
        args.split,
        args.fmt,
        args.steps,
        args.batch_size,
        args.workers,
        args.prefetch,
        args.device,
        args.lr,
        args.seed,
    )
    with tempfile.TemporaryDirectory(prefix="train-tiny-") as tmp:
        report = train(cfg, cfg.build or _synthetic_build(Path(tmp), cfg.seed))
    if args.json:
        print(json.dumps(report, sort_keys=True))
    else:
        print(
            f"{report['steps']} steps, {report['samples_per_s']} samples/s on {report['device']}, "
            f"waiting for data {100 * report['data_wait_share']:.1f}% of the time, "
            f"final loss {report['final_loss']:.4f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
