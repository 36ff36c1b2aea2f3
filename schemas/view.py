"""The geometry of a rendered view: what a reader of frames/ needs to put robot-frame points on them.

Every frame of frames/ is an image of a distortion-free pinhole camera (the video stage's target
view) whose optical centre is the physical lens centre. A :class:`ViewGeometry` records that
camera for one episode, so stages after the video stage (the report, users) can project points
without the video stage's camera models:

- ``K``: 3x3 intrinsics, pixels; pixel centres at integer (u, v) = (column, row), the image
  spanning -0.5 <= u < width - 0.5 and -0.5 <= v < height - 0.5;
- ``R_base_optical``: 3x3 rotation taking optical-frame vectors (z forward, x right, y down) to
  robot base-frame vectors (REP-103: x forward, y left, z up);
- ``lens_base_m``: the lens centre in the base frame, metres; None when the calibration has no
  mounting (then points cannot be placed: :meth:`ViewGeometry.project_base_points` raises);
- ``width_px``, ``height_px``, ``view_id`` (FRAMES.view_id of the frames it made);
- ``coverage``: the share of the view's pixels that see the source image through its lens, 0..1
  (1: no black band; less where the view looks past the image's edge or a fisheye's lens circle:
  a mount or view pitch that does not suit the camera); None when no frame was rendered;
- ``valid_boundary``: where coverage is below 1, the edge between the pixels that see the source
  image and those that do not, as polylines of (u, v) view pixels (sub-pixel, in the pixel
  convention above; the image's own edges are not part of it; a seeing region bounded only by
  black pixels is a closed polyline, its first point repeated last); empty when every pixel sees it.

The video stage writes one JSON document per source (``layout.VIDEO_VIEWS``):
``{"version": 3, "episodes": {episode_id: ViewGeometry.to_dict(), ...}}`` (:func:`views_document`,
:func:`views_from_document`; version 1 documents, without coverage, and version 2 ones, without
the boundary, still read).

The view's field of view and tilt have the open ranges :data:`VIEW_HFOV_RANGE_DEG` and
:data:`VIEW_PITCH_RANGE_DEG` (the registry checks a dataset's or a source's ``view_hfov_deg`` and
``view_pitch_down_deg`` against them); its size is the data contract's 352x128 whatever the field
of view, so a wider view only spreads the same pixels over more angle.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

VIEWS_FORMAT_VERSION = 3
_READABLE_VERSIONS = (1, 2, 3)  # 1: before coverage; 2: before the valid-pixel boundary
VIEW_HFOV_RANGE_DEG = (0.0, 180.0)  # open interval: a pinhole sees less than a half-space
VIEW_PITCH_RANGE_DEG = (-90.0, 90.0)  # open interval: below straight down or up the view flips

Polyline = tuple[tuple[float, float], ...]

Matrix3 = tuple[tuple[float, float, float], tuple[float, float, float], tuple[float, float, float]]


def _matrix3(m: Any, name: str) -> Matrix3:
    a = np.asarray(m, dtype=np.float64)
    if a.shape != (3, 3) or not np.isfinite(a).all():
        raise ValueError(f"{name} must be a finite 3x3 matrix, got {m!r}")
    return tuple(tuple(float(x) for x in row) for row in a)  # type: ignore[return-value]


@dataclass(frozen=True)
class ViewGeometry:
    """One view's pinhole camera and its place on the robot (see the module docstring)."""

    view_id: str
    width_px: int
    height_px: int
    K: Matrix3
    R_base_optical: Matrix3
    lens_base_m: tuple[float, float, float] | None
    coverage: float | None = None
    valid_boundary: tuple[Polyline, ...] = ()

    def __post_init__(self) -> None:
        # Normalise to tuples of floats: equal geometry compares equal and round-trips JSON exactly.
        object.__setattr__(self, "K", _matrix3(self.K, "K"))
        object.__setattr__(self, "R_base_optical", _matrix3(self.R_base_optical, "R_base_optical"))
        if self.lens_base_m is not None:
            lens = tuple(float(x) for x in self.lens_base_m)
            if len(lens) != 3 or not np.isfinite(lens).all():
                raise ValueError(f"lens_base_m must be 3 finite numbers, got {self.lens_base_m!r}")
            object.__setattr__(self, "lens_base_m", lens)
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError(f"view size must be positive, got {self.width_px}x{self.height_px}")
        if self.coverage is not None:
            if not 0.0 <= float(self.coverage) <= 1.0:
                raise ValueError(f"coverage must lie in [0, 1], got {self.coverage!r}")
            object.__setattr__(self, "coverage", float(self.coverage))
        lines = tuple(tuple((float(u), float(v)) for u, v in line) for line in self.valid_boundary)
        if any(len(line) < 2 or not np.isfinite(line).all() for line in lines):
            raise ValueError("valid_boundary polylines need at least 2 finite (u, v) points each")
        object.__setattr__(self, "valid_boundary", lines)

    def to_optical(self, points_base: np.ndarray) -> np.ndarray:
        """Robot-base points (N, 3), metres -> the same points in the optical frame (N, 3), metres.
        Raises ValueError when the lens centre is unknown."""
        if self.lens_base_m is None:
            raise ValueError(f"view {self.view_id}: the lens position is unknown (no camera mounting)")
        p = np.asarray(points_base, dtype=np.float64).reshape(-1, 3) - np.asarray(self.lens_base_m)
        out: np.ndarray = p @ np.asarray(self.R_base_optical)  # row-vector form of R^T p
        return out

    def project_base_points(self, points_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Robot-base points (N, 3), metres -> pixels (N, 2) and validity (N,): in front of the lens
        and inside the image. Pixels of points behind the lens are meaningless (not valid)."""
        q = self.to_optical(points_base)
        front = q[:, 2] > 0
        z = np.where(front, q[:, 2], 1.0)
        K = self.K
        u = K[0][0] * q[:, 0] / z + K[0][1] * q[:, 1] / z + K[0][2]
        v = K[1][1] * q[:, 1] / z + K[1][2]
        uv = np.stack([u, v], axis=1)
        inside = (u >= -0.5) & (u < self.width_px - 0.5) & (v >= -0.5) & (v < self.height_px - 0.5)
        return uv, front & inside

    def to_dict(self) -> dict[str, Any]:
        return {
            "view_id": self.view_id,
            "width_px": self.width_px,
            "height_px": self.height_px,
            "K": [list(r) for r in self.K],
            "R_base_optical": [list(r) for r in self.R_base_optical],
            "lens_base_m": None if self.lens_base_m is None else list(self.lens_base_m),
            "coverage": self.coverage,
            "valid_boundary": [[list(p) for p in line] for line in self.valid_boundary],
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> ViewGeometry:
        """The inverse of :meth:`to_dict`; ValueError naming the problem for a malformed record."""
        try:
            return cls(
                str(d["view_id"]),
                int(d["width_px"]),
                int(d["height_px"]),
                d["K"],
                d["R_base_optical"],
                d["lens_base_m"],
                d.get("coverage"),
                d.get("valid_boundary") or (),
            )
        except KeyError as exc:
            raise ValueError(f"view geometry lacks {exc.args[0]!r}") from None
        except TypeError as exc:
            raise ValueError(f"invalid view geometry: {exc}") from exc


def views_document(views: Mapping[str, ViewGeometry]) -> dict[str, Any]:
    """Episode id -> geometry as the per-source JSON document (episodes sorted by id)."""
    return {"version": VIEWS_FORMAT_VERSION, "episodes": {ep: views[ep].to_dict() for ep in sorted(views)}}


def views_from_document(doc: Any, where: str) -> dict[str, ViewGeometry]:
    """The inverse of :func:`views_document`; ValueError naming ``where`` for a malformed document."""
    if (
        not isinstance(doc, dict)
        or doc.get("version") not in _READABLE_VERSIONS
        or not isinstance(doc.get("episodes"), dict)
    ):
        raise ValueError(f"{where}: not a version-{VIEWS_FORMAT_VERSION} views document")
    try:
        return {str(ep): ViewGeometry.from_dict(g) for ep, g in doc["episodes"].items()}
    except ValueError as exc:
        raise ValueError(f"{where}: {exc}") from exc
