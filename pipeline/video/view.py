"""The target view: the virtual pinhole camera every robot's frames are rendered into.

A :class:`TargetView` is a distortion-free pinhole camera of ``width_px`` x ``height_px`` square
pixels with horizontal field of view ``hfov_deg``, placed at the physical camera's lens centre and
oriented relative to the robot base only: looking straight ahead (base x), level (no roll), tilted
down by ``pitch_down_deg``. The physical mounting's pitch, roll and yaw therefore do not show in the
output, so frames from different robot instances (and lenses) are comparable. ``view_id`` is a hash
of the definition, stored with every frame (FRAMES.view_id).

Conventions are those of :mod:`fleetdata.pipeline.video.camera`: optical frame z forward, x right, y down;
pixel centres at integer (u, v) = (column, row); base frame REP-103 (x forward, y left, z up);
pitch down positive, as ``CameraMount.pitch_rad``.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass
from typing import cast

import numpy as np

from fleetdata.pipeline.video.camera import (
    CameraModel,
    CameraMount,
    DualFisheye,
    FTheta,
    OpenCVFisheye,
    PinholeRadtan,
)
from fleetdata.schemas.tables import IMAGE_HEIGHT, IMAGE_WIDTH
from fleetdata.schemas.view import VIEW_HFOV_RANGE_DEG, VIEW_PITCH_RANGE_DEG, Matrix3, Polyline, ViewGeometry

VIEW_VERSION = 1  # bump when the meaning of a view definition changes (changes every view_id)
FISHEYE_HFOV_DEG = 120.0
DEFAULT_PITCH_DOWN_DEG = 15.0
# Pinhole defaults use the native field of view rounded down to this step, so that instances of one
# lens model share a view (and view_id) and the view stays inside every instance's image.
PINHOLE_HFOV_STEP_DEG = 5.0


@dataclass(frozen=True)
class TargetView:
    """A virtual level pinhole camera (see the module docstring)."""

    hfov_deg: float
    pitch_down_deg: float = DEFAULT_PITCH_DOWN_DEG
    width_px: int = IMAGE_WIDTH
    height_px: int = IMAGE_HEIGHT

    def __post_init__(self) -> None:
        for name, (low, high) in (("hfov_deg", VIEW_HFOV_RANGE_DEG), ("pitch_down_deg", VIEW_PITCH_RANGE_DEG)):
            if not low < getattr(self, name) < high:
                raise ValueError(f"{name} must be in ({low:g}, {high:g}), got {getattr(self, name)}")
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError(f"view size must be positive, got {self.width_px}x{self.height_px}")

    @property
    def camera(self) -> PinholeRadtan:
        """The view as a camera model (distortion-free, principal point at the image centre)."""
        return PinholeRadtan.centred(self.width_px, self.height_px, self.hfov_deg)

    @property
    def focal_px(self) -> float:
        """Focal length (fx = fy, square pixels), pixels."""
        return self.camera.fx

    @property
    def vfov_deg(self) -> float:
        """Vertical field of view (square pixels), degrees."""
        return math.degrees(2 * math.atan((self.height_px / 2) / self.focal_px))

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsics; the principal point is the image centre ((W - 1) / 2, (H - 1) / 2)."""
        return self.camera.K

    @property
    def view_id(self) -> str:
        """16 hex digits of sha256 over the canonical JSON definition (with VIEW_VERSION)."""
        text = json.dumps({"kind": "level_pinhole", "version": VIEW_VERSION, **asdict(self)}, sort_keys=True)
        return hashlib.sha256(text.encode()).hexdigest()[:16]

    def R_base_optical(self) -> np.ndarray:
        """3x3 rotation taking view optical-frame vectors to robot base-frame vectors."""
        level = CameraMount(0.0, 0.0, 0.0, pitch_rad=math.radians(self.pitch_down_deg))
        return level.T_base_optical()[:3, :3]

    def pixel_rays(self) -> np.ndarray:
        """(H, W, 3) unnormalised rays (x, y, 1) of every pixel centre, in the view's optical frame."""
        K = self.K
        u, v = np.meshgrid(np.arange(self.width_px, dtype=np.float64), np.arange(self.height_px, dtype=np.float64))
        return np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], axis=-1)

    def geometry(
        self, mount: CameraMount | None, coverage: float | None = None, boundary: tuple[Polyline, ...] = ()
    ) -> ViewGeometry:
        """The view as rendered for a camera at ``mount``: its pinhole camera placed at the lens centre
        (x_m, y_m, z_m; mount angles do not show in a level view). ``mount`` None: lens position
        unknown. ``coverage``: the share of its pixels that saw the source image (None: unknown);
        ``boundary``: where those pixels end (:func:`fleetdata.pipeline.video.undistort.valid_boundary`)."""
        lens = None if mount is None else (mount.x_m, mount.y_m, mount.z_m)
        # ViewGeometry normalises any finite 3x3 array to its Matrix3 tuples (its __post_init__).
        K, R = cast(Matrix3, self.K), cast(Matrix3, self.R_base_optical())
        return ViewGeometry(self.view_id, self.width_px, self.height_px, K, R, lens, coverage, boundary)

    def project_base_points(self, points_base: np.ndarray, mount: CameraMount) -> tuple[np.ndarray, np.ndarray]:
        """Robot-base points (N, 3), metres -> view pixels (N, 2) and validity (in front, inside the image),
        by :meth:`fleetdata.schemas.view.ViewGeometry.project_base_points` of :meth:`geometry`."""
        return self.geometry(mount).project_base_points(points_base)


def native_hfov_deg(camera: PinholeRadtan | FTheta) -> float:
    """Horizontal field of view of a pinhole (or f-theta) camera's image: the angle between the rays
    through the outer edges of its middle row (distortion included), degrees."""
    # The image covers -0.5 <= u < W - 0.5: take the last representable u inside it.
    edges = np.array([[-0.5, camera.cy], [np.nextafter(camera.width - 0.5, 0.0), camera.cy]])
    rays, valid = camera.unproject(edges)
    if not valid.all():
        raise ValueError(f"the middle row's edges of {camera} do not unproject")
    half_angles = np.arctan2(np.abs(rays[:, 0]), rays[:, 2])
    return math.degrees(2 * float(half_angles.min()))


def default_view(
    camera: CameraModel, pitch_down_deg: float = DEFAULT_PITCH_DOWN_DEG, hfov_deg: float | None = None
) -> TargetView:
    """The default view for a camera model: 120 degrees for fisheye lenses (the forward lens of a dual
    fisheye), the native field of view rounded down to 5 degrees for pinhole cameras, and that but at
    most 120 degrees for f-theta lenses (wide ones, whose full width a pinhole view cannot hold
    without stretching its edges); all overridable."""
    if hfov_deg is None:
        if isinstance(camera, (OpenCVFisheye, DualFisheye)):
            hfov_deg = FISHEYE_HFOV_DEG
        elif isinstance(camera, PinholeRadtan):
            hfov_deg = PINHOLE_HFOV_STEP_DEG * math.floor(native_hfov_deg(camera) / PINHOLE_HFOV_STEP_DEG)
        elif isinstance(camera, FTheta):
            native = PINHOLE_HFOV_STEP_DEG * math.floor(native_hfov_deg(camera) / PINHOLE_HFOV_STEP_DEG)
            hfov_deg = min(FISHEYE_HFOV_DEG, native)
        else:
            raise TypeError(f"no default view for camera type {type(camera).__name__}")
    return TargetView(hfov_deg=float(hfov_deg), pitch_down_deg=float(pitch_down_deg))
