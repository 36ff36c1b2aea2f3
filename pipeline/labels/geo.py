"""GPS geometry for goals: WGS84 to a local metric frame, and the rigid fit between that frame
and odometry.

- :func:`wgs84_to_enu`: geodetic latitude/longitude (deg, WGS84, height taken as 0) to a local
  East-North tangent plane at a reference point, in metres. Exact (geodetic -> ECEF -> ENU); the
  vertical component is dropped, which is what a 2D ground robot needs.
- :func:`fit_rigid_2d`: the least-squares 2D rotation + translation (Umeyama/Kabsch without scale)
  taking points ``src`` onto ``dst``; used to find odom -> ENU from an odometry track and its GPS
  track sampled at the same ticks. GPS and odometry live in different frames (ENU vs. the
  odometry's arbitrary start frame), so an ENU point can only be expressed in the robot frame
  after this rotation is known.
- :func:`fit_rigid_2d_windows`: the same fit over many index windows of one track at once. Wheel
  odometry drifts (a few percent of the distance), so over minutes no single rigid transform
  matches it to GPS; over a window of tens of seconds one does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WGS84_A_M = 6_378_137.0
WGS84_F = 1 / 298.257223563
WGS84_E2 = WGS84_F * (2 - WGS84_F)


def _ecef(lat_rad: np.ndarray, lon_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = WGS84_A_M / np.sqrt(1 - WGS84_E2 * np.sin(lat_rad) ** 2)
    return (
        n * np.cos(lat_rad) * np.cos(lon_rad),
        n * np.cos(lat_rad) * np.sin(lon_rad),
        n * (1 - WGS84_E2) * np.sin(lat_rad),
    )


def wgs84_to_enu(
    lat_deg: np.ndarray, lon_deg: np.ndarray, lat0_deg: float, lon0_deg: float
) -> tuple[np.ndarray, np.ndarray]:
    """(east_m, north_m) of WGS84 points in the tangent plane at (lat0_deg, lon0_deg)."""
    lat, lon = np.radians(np.asarray(lat_deg, float)), np.radians(np.asarray(lon_deg, float))
    lat0, lon0 = np.radians(lat0_deg), np.radians(lon0_deg)
    x, y, z = _ecef(lat, lon)
    x0, y0, z0 = _ecef(np.asarray(lat0), np.asarray(lon0))
    dx, dy, dz = x - x0, y - y0, z - z0
    east = -np.sin(lon0) * dx + np.cos(lon0) * dy
    north = -np.sin(lat0) * np.cos(lon0) * dx - np.sin(lat0) * np.sin(lon0) * dy + np.cos(lat0) * dz
    return east, north


@dataclass(frozen=True)
class Rigid2D:
    """``dst = R(theta_rad) @ src + (tx_m, ty_m)``; ``rms_m`` is the fit's residual RMS and
    ``spread_m`` the RMS distance of ``src`` from its centroid (how well the rotation is observed).
    Fields are floats for one fit, or arrays of one shape for a batch (methods then broadcast)."""

    theta_rad: float | np.ndarray
    tx_m: float | np.ndarray
    ty_m: float | np.ndarray
    rms_m: float | np.ndarray
    spread_m: float | np.ndarray

    def apply(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, s = np.cos(self.theta_rad), np.sin(self.theta_rad)
        return c * x - s * y + self.tx_m, s * x + c * y + self.ty_m

    def invert(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, s = np.cos(self.theta_rad), np.sin(self.theta_rad)
        dx, dy = x - self.tx_m, y - self.ty_m
        return c * dx + s * dy, -s * dx + c * dy


def fit_rigid_2d(src_x: np.ndarray, src_y: np.ndarray, dst_x: np.ndarray, dst_y: np.ndarray) -> Rigid2D:
    """Least-squares rigid transform (no scale) with ``dst ≈ R src + t`` over paired points.

    Closed form: with centred points, theta = atan2(Σ(px·qy − py·qx), Σ(px·qx + py·qy)).
    """
    if len(src_x) < 2:
        raise ValueError("a rigid fit needs at least two point pairs")
    mx, my, nx, ny = src_x.mean(), src_y.mean(), dst_x.mean(), dst_y.mean()
    px, py, qx, qy = src_x - mx, src_y - my, dst_x - nx, dst_y - ny
    theta = float(np.arctan2(np.sum(px * qy - py * qx), np.sum(px * qx + py * qy)))
    c, s = np.cos(theta), np.sin(theta)
    tx, ty = nx - (c * mx - s * my), ny - (s * mx + c * my)
    rx, ry = c * src_x - s * src_y + tx - dst_x, s * src_x + c * src_y + ty - dst_y
    return Rigid2D(
        theta, float(tx), float(ty), float(np.sqrt(np.mean(rx**2 + ry**2))), float(np.sqrt(np.mean(px**2 + py**2)))
    )


def fit_rigid_2d_windows(
    src_x: np.ndarray,
    src_y: np.ndarray,
    dst_x: np.ndarray,
    dst_y: np.ndarray,
    use: np.ndarray,
    lo: np.ndarray,
    hi: np.ndarray,
) -> tuple[Rigid2D, np.ndarray]:
    """:func:`fit_rigid_2d` over the pairs ``i`` with ``use[i]`` in each index window ``[lo[j], hi[j])``:
    a batch :class:`Rigid2D` (one fit per window, NaN where a window has fewer than two pairs) and
    the pair count per window. O(len + windows): every fit comes from prefix sums of the pairs."""
    use = np.asarray(use, bool)
    lo, hi = np.asarray(lo, np.int64), np.asarray(hi, np.int64)
    if not use.any():
        nan = np.full(lo.shape, np.nan)
        return Rigid2D(nan, nan, nan, nan, nan), np.zeros(lo.shape, np.int64)
    # Centre on the used pairs' means first: the sums of squares then stay small (no cancellation).
    x0, y0, e0, n0 = (float(np.mean(v[use])) for v in (src_x, src_y, dst_x, dst_y))
    px, py = np.where(use, src_x - x0, 0.0), np.where(use, src_y - y0, 0.0)
    qx, qy = np.where(use, dst_x - e0, 0.0), np.where(use, dst_y - n0, 0.0)

    def window_sum(v: np.ndarray) -> np.ndarray:
        c = np.concatenate([[0.0], np.cumsum(v)])
        return c[hi] - c[lo]

    count = window_sum(use.astype(np.float64))
    with np.errstate(invalid="ignore", divide="ignore"):
        k = np.where(count >= 2, count, np.nan)
        mx, my, nx, ny = (window_sum(v) / k for v in (px, py, qx, qy))
        a = window_sum(px * qx + py * qy) - k * (mx * nx + my * ny)
        b = window_sum(px * qy - py * qx) - k * (mx * ny - my * nx)
        pp = window_sum(px * px + py * py) - k * (mx * mx + my * my)
        qq = window_sum(qx * qx + qy * qy) - k * (nx * nx + ny * ny)
        theta = np.arctan2(b, a)
        c, s = np.cos(theta), np.sin(theta)
        tx = nx + e0 - (c * (mx + x0) - s * (my + y0))
        ty = ny + n0 - (s * (mx + x0) + c * (my + y0))
        rms = np.sqrt(np.maximum(pp + qq - 2 * np.hypot(a, b), 0.0) / k)
        spread = np.sqrt(np.maximum(pp, 0.0) / k)
    return Rigid2D(theta, tx, ty, rms, spread), count.astype(np.int64)
