"""Camera models and camera mounts (pure numpy, vectorised).

Conventions shared by every model in this module:

- Optical frame (ROS optical convention): z forward along the optical axis, x right, y down.
  3D points are in metres (only their direction matters for projection).
- Pixel coordinates (u, v) = (column, row) in pixels, OpenCV convention: the centre of the pixel at
  row i, column j is (u, v) = (j, i), so an image of width W and height H covers
  -0.5 <= u < W - 0.5 and -0.5 <= v < H - 0.5 ("inside the image").
- Angles are in radians.

Every model offers:

- ``project(points_cam (N,3)) -> (uv (N,2) float64, valid (N,) bool)``; valid means in front of the
  lens, within its field of view and inside the image. Invalid rows hold finite but meaningless
  numbers; callers must mask them.
- ``unproject(uv (N,2)) -> (rays (N,3) unit vectors in the optical frame, valid (N,) bool)``; valid means
  the pixel is inside the image and maps to a ray of the lens. Invalid rows hold (0, 0, 1).
- ``scaled(factor)``: the same lens for the image resized to round(W*factor) x round(H*factor)
  (as cv2.resize does, pixel centres mapped with u' = (u + 0.5) * sx - 0.5, sx = W'/W).
- ``to_dict()`` / ``from_dict()``: JSON-serialisable dicts whose "model" key is the class's ``MODEL``;
  floats round-trip exactly. ``camera_from_dict`` dispatches on the "model" key through
  :data:`CAMERA_MODELS`, the one registry of model names (:func:`model_class` looks one up).

Single-lens OpenCV models also expose ``K`` (3x3) and ``D`` (distortion vector) in OpenCV's conventions
(:class:`FTheta`, a polynomial lens, has neither).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any, ClassVar, Self, TypeVar, Union, get_args

import numpy as np

_NEWTON_MAX_ITER = 60
_NEWTON_TOL = 1e-15

# Angles evaluated elementwise: an array of them, or one (a lens's half field of view).
_Angles = TypeVar("_Angles", np.ndarray, np.float64)


def _smallest_positive_root(coeffs_low_to_high: list[float], upper: float) -> float:
    """Smallest real root s in (0, upper] of the polynomial sum(c_i * s**i), or ``upper`` if none."""
    coeffs = np.trim_zeros(np.asarray(coeffs_low_to_high, dtype=np.float64), "b")
    if coeffs.size <= 1:
        return upper
    roots = np.roots(coeffs[::-1])
    real = roots[np.abs(roots.imag) <= 1e-12 * np.maximum(1.0, np.abs(roots.real))].real
    real = real[(real > 0.0) & (real <= upper)]
    return float(real.min()) if real.size else upper


def inside_image(uv: np.ndarray, width: int, height: int) -> np.ndarray:
    """(N,) bool: pixels uv (N,2) inside a width x height image, -0.5 <= u < W - 0.5 and
    -0.5 <= v < H - 0.5 (the pixel-centre convention of the module docstring)."""
    u, v = uv[:, 0], uv[:, 1]
    return (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)


def _as_points(points: np.ndarray, dim: int) -> np.ndarray:
    return np.asarray(points, dtype=np.float64).reshape(-1, dim)


def _scaled_size(width: int, height: int, factor: float) -> tuple[int, int, float, float]:
    """New (width, height) for a resize by ``factor`` and the exact per-axis scales cv2.resize uses."""
    if factor <= 0:
        raise ValueError(f"scale factor must be positive, got {factor}")
    new_w, new_h = max(1, round(width * factor)), max(1, round(height * factor))
    return new_w, new_h, new_w / width, new_h / height


def _check_intrinsics(width: int, height: int, fx: float, fy: float) -> None:
    if width <= 0 or height <= 0:
        raise ValueError(f"image size must be positive, got {width}x{height}")
    if not (fx > 0 and fy > 0):
        raise ValueError(f"focal lengths must be positive, got fx={fx}, fy={fy}")


def _kwargs_from(cls: type[_SingleLens | DualFisheye | FTheta], d: dict[str, Any]) -> dict[str, Any]:
    """The constructor arguments in ``d``, a ``cls.to_dict()`` output; ValueError for another model or
    unknown keys."""
    model = cls.MODEL
    if d.get("model") != model:
        raise ValueError(f"expected model {model!r}, got {d.get('model')!r}")
    names = {f.name for f in fields(cls)}
    unknown = set(d) - names - {"model"}
    if unknown:
        raise ValueError(f"unknown keys for {model}: {sorted(unknown)}")
    return {k: v for k, v in d.items() if k in names}


@dataclass(frozen=True)
class _SingleLens:
    """What every single-lens model shares: image size and OpenCV pinhole intrinsics (pixels, no skew).

    Subclasses add their distortion coefficients as further fields (after these six, so positional
    construction and ``to_dict`` key order are width, height, fx, fy, cx, cy, coefficients...) and
    set ``MODEL``.
    """

    MODEL: ClassVar[str]

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float

    def __post_init__(self) -> None:
        _check_intrinsics(self.width, self.height, self.fx, self.fy)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, factor: float) -> Self:
        """The same lens (same class and coefficients) for the image resized by ``factor`` (see the
        module docstring)."""
        w, h, sx, sy = _scaled_size(self.width, self.height, factor)
        return replace(
            self,
            width=w,
            height=h,
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
        )

    def to_dict(self) -> dict[str, Any]:
        """{"model": MODEL, then every field in declaration order}: sizes as int, the rest as float or None."""
        out: dict[str, Any] = {"model": self.MODEL}
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in ("width", "height"):
                out[f.name] = int(value)
            else:
                out[f.name] = None if value is None else float(value)
        return out

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Self:
        return cls(**_kwargs_from(cls, d))


@dataclass(frozen=True)
class OpenCVFisheye(_SingleLens):
    """OpenCV fisheye (equidistant + polynomial) lens, exactly as cv2.fisheye.projectPoints defines it.

    A point (X, Y, Z) in the optical frame at angle theta = atan2(sqrt(X^2 + Y^2), Z) from the optical
    axis maps to theta_d = theta * (1 + k1 theta^2 + k2 theta^4 + k3 theta^6 + k4 theta^8) and
    u = fx * theta_d * X / r + cx, v = fy * theta_d * Y / r + cy (r = sqrt(X^2 + Y^2); no skew).
    Using atan2 instead of OpenCV's atan(r / Z) keeps the model valid beyond 90 degrees off-axis; for
    Z > 0 both agree. Intrinsics are in pixels (pixel-centre convention of the module docstring).

    max_theta_rad is the lens half field of view: the largest theta that reaches the sensor (None: the
    largest theta for which theta_d(theta) is increasing, at most pi). It must not exceed that limit,
    so that unproject is unambiguous.
    """

    MODEL: ClassVar[str] = "opencv_fisheye"

    k1: float = 0.0
    k2: float = 0.0
    k3: float = 0.0
    k4: float = 0.0
    max_theta_rad: float | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        limit = self._monotonic_theta_rad()
        if self.max_theta_rad is not None and not 0.0 < self.max_theta_rad <= limit:
            raise ValueError(f"max_theta_rad={self.max_theta_rad} outside (0, {limit}] where theta_d is increasing")

    def _monotonic_theta_rad(self) -> float:
        # d theta_d / d theta = 1 + 3 k1 s + 5 k2 s^2 + 7 k3 s^3 + 9 k4 s^4 with s = theta^2.
        s = _smallest_positive_root([1.0, 3 * self.k1, 5 * self.k2, 7 * self.k3, 9 * self.k4], math.pi**2)
        return math.sqrt(s)

    @property
    def theta_max_rad(self) -> float:
        """Half field of view actually used (max_theta_rad resolved), radians."""
        return self._monotonic_theta_rad() if self.max_theta_rad is None else self.max_theta_rad

    @property
    def D(self) -> np.ndarray:
        """(k1, k2, k3, k4), as cv2.fisheye expects."""
        return np.array([self.k1, self.k2, self.k3, self.k4])

    def _theta_d(self, theta: _Angles) -> _Angles:
        t2 = theta * theta
        return theta * (1.0 + t2 * (self.k1 + t2 * (self.k2 + t2 * (self.k3 + t2 * self.k4))))

    def _dtheta_d(self, theta: np.ndarray) -> np.ndarray:
        t2 = theta * theta
        return 1.0 + t2 * (3 * self.k1 + t2 * (5 * self.k2 + t2 * (7 * self.k3 + t2 * 9 * self.k4)))

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Optical-frame points (N,3) -> pixels (N,2) and validity (N,), see the module docstring."""
        p = _as_points(points_cam, 3)
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        r = np.hypot(x, y)
        theta = np.arctan2(r, z)
        # theta_d / r, with the on-axis limit (r == 0) mapping to the principal point.
        scale = np.divide(self._theta_d(theta), r, out=np.zeros_like(r), where=r > 0)
        uv = np.stack([self.fx * scale * x + self.cx, self.fy * scale * y + self.cy], axis=1)
        on_axis_behind = (r == 0) & (z <= 0)
        valid = ~on_axis_behind & (theta <= self.theta_max_rad) & inside_image(uv, self.width, self.height)
        return uv, valid

    def unproject(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N,2) -> unit rays (N,3) in the optical frame and validity (N,).

        Inverts theta_d(theta) by safeguarded Newton iterations (bisection fallback) on [0, theta_max].
        """
        q = _as_points(uv, 2)
        mx = (q[:, 0] - self.cx) / self.fx
        my = (q[:, 1] - self.cy) / self.fy
        theta_d = np.hypot(mx, my)
        theta_max = self.theta_max_rad
        reachable = theta_d <= self._theta_d(np.float64(theta_max))
        target = np.minimum(theta_d, self._theta_d(np.float64(theta_max)))
        lo = np.zeros_like(target)
        hi = np.full_like(target, theta_max)
        theta = np.minimum(target, theta_max)
        for _ in range(_NEWTON_MAX_ITER):
            f = self._theta_d(theta) - target
            if np.max(np.abs(f), initial=0.0) <= _NEWTON_TOL:
                break
            hi = np.where(f > 0, theta, hi)
            lo = np.where(f <= 0, theta, lo)
            with np.errstate(divide="ignore", invalid="ignore"):
                step = theta - f / self._dtheta_d(theta)
            theta = np.where((step >= lo) & (step <= hi), step, 0.5 * (lo + hi))
        sin_over = np.divide(np.sin(theta), theta_d, out=np.zeros_like(theta), where=theta_d > 0)
        rays = np.stack([sin_over * mx, sin_over * my, np.cos(theta)], axis=1)
        valid = reachable & inside_image(q, self.width, self.height)
        rays[~valid] = (0.0, 0.0, 1.0)
        return rays, valid


@dataclass(frozen=True)
class PinholeRadtan(_SingleLens):
    """OpenCV pinhole camera with plumb_bob distortion, as cv2.projectPoints with D = (k1, k2, p1, p2, k3).

    x = X/Z, y = Y/Z, r^2 = x^2 + y^2, radial = 1 + k1 r^2 + k2 r^4 + k3 r^6,
    x_d = x radial + 2 p1 x y + p2 (r^2 + 2 x^2), y_d = y radial + p1 (r^2 + 2 y^2) + 2 p2 x y,
    u = fx x_d + cx, v = fy y_d + cy. Intrinsics in pixels.

    Radial distortion folds back beyond the radius where r * radial(r) stops increasing; points beyond
    it (``r2_max``) are invalid, so far off-axis points never alias into the image.
    """

    MODEL: ClassVar[str] = "pinhole_radtan"

    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    k3: float = 0.0

    @classmethod
    def centred(cls, width: int, height: int, hfov_deg: float) -> PinholeRadtan:
        """The distortion-free pinhole of width x height square pixels whose image spans ``hfov_deg``
        (in (0, 180)) horizontally, principal point at the image centre ((W - 1) / 2, (H - 1) / 2)."""
        f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
        return cls(width, height, f, f, (width - 1) / 2, (height - 1) / 2)

    @property
    def r2_max(self) -> float:
        """Largest squared normalised radius with increasing radial distortion (inf if unbounded)."""
        return _smallest_positive_root([1.0, 3 * self.k1, 5 * self.k2, 7 * self.k3], math.inf)

    @property
    def D(self) -> np.ndarray:
        """(k1, k2, p1, p2, k3), as cv2.projectPoints expects."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3])

    def _radial(self, r2: np.ndarray) -> np.ndarray:
        return 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))

    def _dradial(self, r2: np.ndarray) -> np.ndarray:
        """d radial / d r^2."""
        return self.k1 + r2 * (2 * self.k2 + r2 * 3 * self.k3)

    def _distort(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r2 = x * x + y * y
        radial = self._radial(r2)
        xd = x * radial + 2 * self.p1 * x * y + self.p2 * (r2 + 2 * x * x)
        yd = y * radial + self.p1 * (r2 + 2 * y * y) + 2 * self.p2 * x * y
        return xd, yd

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Optical-frame points (N,3) -> pixels (N,2) and validity (N,), see the module docstring."""
        p = _as_points(points_cam, 3)
        z = p[:, 2]
        front = z > 0
        safe_z = np.where(front, z, 1.0)
        x, y = p[:, 0] / safe_z, p[:, 1] / safe_z
        xd, yd = self._distort(x, y)
        uv = np.stack([self.fx * xd + self.cx, self.fy * yd + self.cy], axis=1)
        valid = front & (x * x + y * y <= self.r2_max) & inside_image(uv, self.width, self.height)
        return uv, valid

    def unproject(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N,2) -> unit rays (N,3) and validity (N,).

        Solves distort(x, y) = observed by 2D Newton iterations started, like cv2.undistortPoints, at
        the distorted point; converges to the same undistorted point as cv2.undistortPoints iterated to
        convergence.
        """
        q = _as_points(uv, 2)
        xd0 = (q[:, 0] - self.cx) / self.fx
        yd0 = (q[:, 1] - self.cy) / self.fy
        x, y = xd0.copy(), yd0.copy()
        p1, p2 = self.p1, self.p2
        for _ in range(_NEWTON_MAX_ITER):
            xd, yd = self._distort(x, y)
            ex, ey = xd - xd0, yd - yd0
            if np.max(np.abs(ex) + np.abs(ey), initial=0.0) <= _NEWTON_TOL:
                break
            r2 = x * x + y * y
            radial, dradial = self._radial(r2), self._dradial(r2)
            jxx = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
            jyy = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
            jxy = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
            det = jxx * jyy - jxy * jxy
            safe_det = np.where(det != 0, det, 1.0)
            x = x - (jyy * ex - jxy * ey) / safe_det
            y = y - (jxx * ey - jxy * ex) / safe_det
        xd, yd = self._distort(x, y)
        converged = np.abs(xd - xd0) + np.abs(yd - yd0) <= 1e-9
        valid = converged & (x * x + y * y <= self.r2_max) & inside_image(q, self.width, self.height)
        rays = np.stack([x, y, np.ones_like(x)], axis=1)
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        rays[~valid] = (0.0, 0.0, 1.0)
        return rays, valid


@dataclass(frozen=True)
class PinholeRational(PinholeRadtan):
    """OpenCV pinhole camera with the rational radial model, as cv2.projectPoints with the 8-vector
    D = (k1, k2, p1, p2, k3, k4, k5, k6) (``CALIB_RATIONAL_MODEL``; ZED cameras are calibrated so):
    radial = (1 + k1 r^2 + k2 r^4 + k3 r^6) / (1 + k4 r^2 + k5 r^4 + k6 r^6), the rest as
    :class:`PinholeRadtan`. Valid up to the radius where r * radial(r) stops increasing or the
    denominator reaches zero."""

    MODEL: ClassVar[str] = "pinhole_rational"

    k4: float = 0.0
    k5: float = 0.0
    k6: float = 0.0

    def _num_den(self) -> tuple[np.ndarray, np.ndarray]:
        """Numerator and denominator polynomials of radial(s), s = r^2 (coefficients low to high)."""
        return np.array([1.0, self.k1, self.k2, self.k3]), np.array([1.0, self.k4, self.k5, self.k6])

    @property
    def r2_max(self) -> float:
        """Smallest s = r^2 > 0 where d(r radial)/dr = (N D + 2 s (N' D - N D')) / D^2 or D reaches 0."""
        num, den = (np.polynomial.Polynomial(c) for c in self._num_den())
        s = np.polynomial.Polynomial([0.0, 1.0])
        fold = num * den + 2 * s * (num.deriv() * den - num * den.deriv())
        fold_s = _smallest_positive_root(list(fold.coef), math.inf)
        return min(fold_s, _smallest_positive_root(list(den.coef), math.inf))

    @property
    def D(self) -> np.ndarray:
        """(k1, k2, p1, p2, k3, k4, k5, k6), as cv2.projectPoints expects."""
        return np.array([self.k1, self.k2, self.p1, self.p2, self.k3, self.k4, self.k5, self.k6])

    def _radial(self, r2: np.ndarray) -> np.ndarray:
        num = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        return num / (1.0 + r2 * (self.k4 + r2 * (self.k5 + r2 * self.k6)))

    def _dradial(self, r2: np.ndarray) -> np.ndarray:
        num = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3))
        den = 1.0 + r2 * (self.k4 + r2 * (self.k5 + r2 * self.k6))
        dnum = self.k1 + r2 * (2 * self.k2 + r2 * 3 * self.k3)
        dden = self.k4 + r2 * (2 * self.k5 + r2 * 3 * self.k6)
        return (dnum * den - num * dden) / (den * den)


def _flip_front_back(p: np.ndarray) -> np.ndarray:
    """Rotate 180 degrees about the optical y axis: front-lens frame <-> back-lens frame."""
    return p * np.array([-1.0, 1.0, -1.0])


@dataclass(frozen=True)
class DualFisheye:
    """Side-by-side dual fisheye image (Ricoh Theta style), width x height pixels.

    The front lens fills the left half (columns 0 .. width/2 - 1), the back lens the right half. The
    camera's optical frame is the front lens's; the back lens's optical frame is rotated 180 degrees
    about the optical y axis (it looks backward: back-lens point = (-X, Y, -Z)). Each lens's intrinsics
    are in its own half-image pixels (the back lens's cx is measured from column width/2), and each
    lens's width/height must be width/2 x height.

    project uses the lens whose optical axis is nearer the point (front when Z >= 0), falling back to
    the other lens when the point is outside the nearer lens's image. K and D are per lens
    (``front.K``, ``back.D``): no single OpenCV matrix describes the whole image.
    """

    MODEL: ClassVar[str] = "dual_fisheye"

    width: int
    height: int
    front: OpenCVFisheye
    back: OpenCVFisheye

    def __post_init__(self) -> None:
        half = self.width // 2
        if self.width % 2 or any((lens.width, lens.height) != (half, self.height) for lens in (self.front, self.back)):
            raise ValueError(
                f"dual fisheye {self.width}x{self.height} needs two {half}x{self.height} lenses, got "
                f"{self.front.width}x{self.front.height} and {self.back.width}x{self.back.height}"
            )

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Front-lens optical-frame points (N,3) -> whole-image pixels (N,2) and validity (N,)."""
        p = _as_points(points_cam, 3)
        uv_f, valid_f = self.front.project(p)
        uv_b, valid_b = self.back.project(_flip_front_back(p))
        uv_b[:, 0] += self.width // 2
        use_front = valid_f & ((p[:, 2] >= 0) | ~valid_b)
        uv = np.where(use_front[:, None], uv_f, uv_b)
        return uv, valid_f | valid_b

    def unproject(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Whole-image pixels (N,2) -> unit rays (N,3) in the front-lens optical frame and validity."""
        q = _as_points(uv, 2)
        half = self.width // 2
        in_back = q[:, 0] >= half - 0.5
        rays = np.empty((q.shape[0], 3))
        valid = np.empty(q.shape[0], dtype=bool)
        rays[~in_back], valid[~in_back] = self.front.unproject(q[~in_back])
        back_rays, valid[in_back] = self.back.unproject(q[in_back] - (half, 0.0))
        rays[in_back] = _flip_front_back(back_rays)
        valid &= inside_image(q, self.width, self.height)
        rays[~valid] = (0.0, 0.0, 1.0)
        return rays, valid

    def scaled(self, factor: float) -> DualFisheye:
        """Both lenses scaled by ``factor``; the whole image is 2 * round(width/2 * factor) wide."""
        front, back = self.front.scaled(factor), self.back.scaled(factor)
        return DualFisheye(2 * front.width, front.height, front, back)

    def to_dict(self) -> dict[str, Any]:
        return {
            "model": self.MODEL,
            "width": self.width,
            "height": self.height,
            "front": self.front.to_dict(),
            "back": self.back.to_dict(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> DualFisheye:
        kw = _kwargs_from(cls, d)
        return cls(kw["width"], kw["height"], OpenCVFisheye.from_dict(kw["front"]), OpenCVFisheye.from_dict(kw["back"]))


def _poly(coeffs: tuple[float, ...], x: np.ndarray) -> np.ndarray:
    """sum(c_i * x**i) by Horner's rule (coefficients low to high order)."""
    out = np.zeros_like(x)
    for c in reversed(coeffs):
        out = out * x + c
    return out


def _dpoly(coeffs: tuple[float, ...]) -> tuple[float, ...]:
    """Coefficients (low to high) of the derivative of sum(c_i * x**i)."""
    return tuple(i * c for i, c in enumerate(coeffs))[1:] or (0.0,)


@dataclass(frozen=True)
class FTheta:
    """NVIDIA's f-theta lens (DriveWorks ``FTheta``, the PhysicalAI-AV devkit's ``FThetaCameraModel``).

    A point at angle theta = atan2(sqrt(X^2 + Y^2), Z) from the optical axis lands at radius
    r = fw(theta) = sum(fw_poly[i] * theta**i) pixels from the principal point (cx, cy), along the
    direction of (X, Y): u = cx + r X / sqrt(X^2 + Y^2), v = cy + r Y / sqrt(X^2 + Y^2) (the devkit's
    ``ray2pixel``). ``bw_poly`` is the release's backward polynomial theta = bw(r) (pixels ->
    radians, the devkit's ``pixel2ray``), a fitted inverse of fw: here it only seeds the Newton
    iterations that invert fw exactly, so project and unproject are each other's inverse to
    machine precision; they agree with the devkit's pixel2ray to the accuracy of that fit. Pixels
    follow the module's pixel-centre convention (the release's cx, cy are taken as such).

    max_angle_rad is the lens half field of view (None: the largest theta at most pi for which fw is
    increasing); it must not exceed that limit, so that unproject is unambiguous.
    """

    MODEL: ClassVar[str] = "ftheta"

    width: int
    height: int
    cx: float
    cy: float
    fw_poly: tuple[float, ...]
    bw_poly: tuple[float, ...]
    max_angle_rad: float | None = None

    def __post_init__(self) -> None:
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        object.__setattr__(self, "fw_poly", tuple(float(c) for c in self.fw_poly))
        object.__setattr__(self, "bw_poly", tuple(float(c) for c in self.bw_poly))
        values = (self.cx, self.cy, *self.fw_poly, *self.bw_poly)
        if len(self.fw_poly) < 2 or not self.bw_poly or not all(math.isfinite(v) for v in values):
            raise ValueError(f"f-theta needs finite cx, cy and polynomials of degree >= 1, got {self}")
        if not self.fw_poly[1] > 0:
            raise ValueError(f"forward polynomial must increase from theta = 0 (fw_poly[1] > 0), got {self.fw_poly}")
        limit = self._monotonic_angle_rad()
        if self.max_angle_rad is not None and not 0.0 < self.max_angle_rad <= limit:
            raise ValueError(f"max_angle_rad={self.max_angle_rad} outside (0, {limit}] where fw is increasing")

    def _monotonic_angle_rad(self) -> float:
        return _smallest_positive_root(list(_dpoly(self.fw_poly)), math.pi)

    @property
    def theta_max_rad(self) -> float:
        """Half field of view actually used (max_angle_rad resolved), radians."""
        return self._monotonic_angle_rad() if self.max_angle_rad is None else self.max_angle_rad

    def radius_px(self, theta_rad: np.ndarray | float) -> np.ndarray:
        """fw(theta): pixel radius of rays at ``theta_rad`` off the optical axis."""
        return _poly(self.fw_poly, np.asarray(theta_rad, dtype=np.float64))

    def project(self, points_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Optical-frame points (N,3) -> pixels (N,2) and validity (N,), see the module docstring."""
        p = _as_points(points_cam, 3)
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        r_xy = np.hypot(x, y)
        theta = np.arctan2(r_xy, z)
        scale = np.divide(self.radius_px(theta), r_xy, out=np.zeros_like(r_xy), where=r_xy > 0)
        uv = np.stack([scale * x + self.cx, scale * y + self.cy], axis=1)
        on_axis_behind = (r_xy == 0) & (z <= 0)
        valid = ~on_axis_behind & (theta <= self.theta_max_rad) & inside_image(uv, self.width, self.height)
        return uv, valid

    def unproject(self, uv: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N,2) -> unit rays (N,3) in the optical frame and validity (N,).

        Solves fw(theta) = r on [0, theta_max] by safeguarded Newton iterations (bisection
        fallback), started at bw(r)."""
        q = _as_points(uv, 2)
        dx, dy = q[:, 0] - self.cx, q[:, 1] - self.cy
        r = np.hypot(dx, dy)
        theta_max = self.theta_max_rad
        r_max = float(self.radius_px(np.float64(theta_max)))
        reachable = r <= r_max
        target = np.minimum(r, r_max)
        lo = np.zeros_like(target)
        hi = np.full_like(target, theta_max)
        theta = np.clip(_poly(self.bw_poly, target), 0.0, theta_max)
        dfw = _dpoly(self.fw_poly)
        for _ in range(_NEWTON_MAX_ITER):
            f = self.radius_px(theta) - target
            if np.max(np.abs(f), initial=0.0) <= _NEWTON_TOL * max(1.0, r_max):
                break
            hi = np.where(f > 0, theta, hi)
            lo = np.where(f <= 0, theta, lo)
            with np.errstate(divide="ignore", invalid="ignore"):
                step = theta - f / _poly(dfw, theta)
            theta = np.where((step >= lo) & (step <= hi), step, 0.5 * (lo + hi))
        sin_over = np.divide(np.sin(theta), r, out=np.zeros_like(theta), where=r > 0)
        rays = np.stack([sin_over * dx, sin_over * dy, np.cos(theta)], axis=1)
        valid = reachable & inside_image(q, self.width, self.height)
        rays[~valid] = (0.0, 0.0, 1.0)
        return rays, valid

    def scaled(self, factor: float) -> FTheta:
        """The same lens for the image resized by ``factor``. f-theta radii are isotropic, so the
        radius scales by the geometric mean s of the two axis scales (equal to both for any resize
        that keeps the aspect ratio exactly); the principal point maps as the module docstring says."""
        w, h, sx, sy = _scaled_size(self.width, self.height, factor)
        s = math.sqrt(sx * sy)
        return FTheta(
            w,
            h,
            (self.cx + 0.5) * sx - 0.5,
            (self.cy + 0.5) * sy - 0.5,
            tuple(c * s for c in self.fw_poly),
            tuple(c / s**i for i, c in enumerate(self.bw_poly)),
            self.max_angle_rad,
        )

    def to_dict(self) -> dict[str, Any]:
        """{"model", width, height, cx, cy, fw_poly: [...], bw_poly: [...], max_angle_rad (float or None)}."""
        return {
            "model": self.MODEL,
            "width": int(self.width),
            "height": int(self.height),
            "cx": float(self.cx),
            "cy": float(self.cy),
            "fw_poly": [float(c) for c in self.fw_poly],
            "bw_poly": [float(c) for c in self.bw_poly],
            "max_angle_rad": None if self.max_angle_rad is None else float(self.max_angle_rad),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FTheta:
        kw = _kwargs_from(cls, d)
        for key in ("fw_poly", "bw_poly"):
            if not isinstance(kw.get(key), (list, tuple)):
                raise ValueError(f"{cls.MODEL}: {key} must be a list of coefficients, got {kw.get(key)!r}")
            kw[key] = tuple(float(c) for c in kw[key])
        return cls(**kw)


# Adding a model is adding its class here: CAMERA_MODELS, model_class and camera_from_dict follow.
CameraModel = Union[OpenCVFisheye, PinholeRadtan, PinholeRational, DualFisheye, FTheta]

CAMERA_MODELS: dict[str, type[CameraModel]] = {cls.MODEL: cls for cls in get_args(CameraModel)}


def model_class(name: Any) -> type[CameraModel]:
    """The camera class whose ``MODEL`` is ``name``; ValueError naming the known models for any other
    value (an unknown or missing name, or one that is not a string)."""
    cls = CAMERA_MODELS.get(name) if isinstance(name, str) else None
    if cls is None:
        raise ValueError(f"unknown camera model {name!r}; known: {sorted(CAMERA_MODELS)}")
    return cls


def camera_from_dict(d: dict[str, Any]) -> CameraModel:
    """Rebuild any camera model from its ``to_dict()`` output (dispatch on the "model" key)."""
    return model_class(d.get("model")).from_dict(d)


def _rot_x(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rot_y(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# Columns: the optical axes expressed in the camera body frame (x forward, y left, z up):
# optical x (right) = -body y, optical y (down) = -body z, optical z (forward) = body x.
_R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class CameraMount:
    """Pose of the camera body in the robot base frame (REP-103: x forward, y left, z up; metres).

    The camera body frame is x forward (along the optical axis), y left, z up. Its orientation is
    R_base_body = Rz(yaw_rad) @ Ry(pitch_rad) @ Rx(roll_rad) (ROS roll-pitch-yaw). Because y points
    left, pitch_rad > 0 tilts the optical axis DOWN toward the ground; yaw_rad > 0 turns it left;
    roll_rad > 0 turns the body about its forward axis so that its left (y) side goes up.
    The optical frame (z forward, x right, y down) is fixed to the body: z = body x, x = -body y,
    y = -body z.
    """

    x_m: float
    y_m: float
    z_m: float
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0

    def R_base_body(self) -> np.ndarray:
        """3x3 rotation taking body-frame vectors to base-frame vectors."""
        return _rot_z(self.yaw_rad) @ _rot_y(self.pitch_rad) @ _rot_x(self.roll_rad)

    def T_base_optical(self) -> np.ndarray:
        """4x4 homogeneous transform mapping points in the optical frame to the robot base frame:
        p_base = T[:3, :3] @ p_optical + T[:3, 3] (T[:3, 3] is the lens centre in the base frame)."""
        T = np.eye(4)
        T[:3, :3] = self.R_base_body() @ _R_BODY_OPTICAL
        T[:3, 3] = (self.x_m, self.y_m, self.z_m)
        return T

    def to_dict(self) -> dict[str, Any]:
        return {f.name: float(getattr(self, f.name)) for f in fields(self)}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CameraMount:
        return cls(**{f.name: float(d[f.name]) for f in fields(cls)})
