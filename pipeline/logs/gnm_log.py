"""The GNM processed layout as a log: one folder per trajectory, ``traj_data.pkl`` + ``0.jpg`` ...

``traj_data.pkl`` holds ``position`` (N, 2) metres and ``yaw`` (N,) radians in the trajectory's
odom frame, one entry per image, sampled at a fixed rate (GNM's default 4 Hz, the dataset's
``camera.rate_hz``). The layout has no clock: message i is timed ``i / rate_hz`` s from zero as its
receive time, with no header stamp, so consumers fall back to the receive clock and record it.

Topics (fixed names, what a dataset's ``topics:`` lists): ``images``
(``sensor_msgs/msg/CompressedImage``: the bytes of ``<i>.jpg``) and ``traj_data``
(``geometry_msgs/msg/PoseStamped``: position and yaw, no velocities). Messages come in time order,
pose i before image i; only the first min(poses, highest image number + 1) entries are used,
and a missing or unreadable ``<i>.jpg`` in between is a ``BadMsg`` (its ticks then lack a frame).
"""

from __future__ import annotations

import pickle
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path

import numpy as np

from fleetdata.pipeline.logs.errors import READ_ERRORS, LogError
from fleetdata.pipeline.logs.messages import (
    COMPRESSED_TYPE,
    POSE_TYPE,
    BadMsg,
    ImageMsg,
    PoseMsg,
    Record,
    still_encoding,
)
from fleetdata.pipeline.logs.reader import LogReader

IMAGE_TOPIC, POSE_TOPIC = "images", "traj_data"


def _image_count(folder: Path) -> int:
    """1 + the highest N of the ``N.jpg`` files (0 without any): a missing one in between is a gap
    in the stream (a BadMsg when read), not the end of the trajectory."""
    numbers = [int(p.stem) for p in folder.glob("*.jpg") if p.stem.isdigit()]
    return max(numbers) + 1 if numbers else 0


class GnmLog(LogReader):
    def __init__(self, path: Path, source: str, rate_hz: float):
        self.path, self.source = Path(path), source
        pkl = self.path / "traj_data.pkl"
        try:
            with pkl.open("rb") as fh:
                data = pickle.load(fh)  # noqa: S301 - GNM's own format; sources are trusted inputs
            self._xy = np.asarray(data["position"], dtype=np.float64).reshape(-1, 2)
            self._yaw = np.asarray(data["yaw"], dtype=np.float64).reshape(-1)
        except (*READ_ERRORS, pickle.UnpicklingError, TypeError) as exc:
            raise LogError("unreadable", f"{source}: cannot read traj_data.pkl: {type(exc).__name__}: {exc}") from exc
        if rate_hz <= 0:
            raise LogError("unreadable", f"{source}: a GNM folder needs the dataset's camera.rate_hz (got {rate_hz})")
        self._n = min(len(self._xy), len(self._yaw), _image_count(self.path))
        self._period_ns = 1e9 / rate_hz
        self.topics = {IMAGE_TOPIC: COMPRESSED_TYPE, POSE_TOPIC: POSE_TYPE}

    def read(
        self,
        roles: Mapping[str, str],
        want_image: Callable[[int], bool] | None = None,
        tf_frames: tuple[str, str] | None = None,
    ) -> Iterator[tuple[str, Record]]:
        role_of = {topic: role for role, topic in roles.items()}
        for i in range(self._n):
            t_ns = int(round(i * self._period_ns))
            if POSE_TOPIC in role_of:
                yield (
                    role_of[POSE_TOPIC],
                    PoseMsg(0, t_ns, float(self._xy[i, 0]), float(self._xy[i, 1]), float(self._yaw[i])),
                )
            if IMAGE_TOPIC in role_of:
                yield role_of[IMAGE_TOPIC], self._image(i, t_ns, want_image)

    def _image(self, i: int, t_ns: int, want_image: Callable[[int], bool] | None) -> ImageMsg | BadMsg:
        if want_image is not None and not want_image(i):
            return ImageMsg(i, 0, t_ns, "compressed", "")
        try:
            data = (self.path / f"{i}.jpg").read_bytes()
        except OSError as exc:
            return BadMsg("image", i, t_ns, f"{i}.jpg cannot be read ({type(exc).__name__}: {exc})")
        return ImageMsg(i, 0, t_ns, "compressed", still_encoding(data), data)
