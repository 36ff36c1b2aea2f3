"""GPS geometry for goals: WGS84 to a local metric frame, and the rigid fit between that frame
and odometry.

- :func:`wgs84_to_enu`: geodetic latitude/longitude (deg, WGS84, height taken as 0) to a local
  East-North tangent plane at a reference point, in metres. Exact (geodetic -> ECEF -> ENU); the
  vertical component is dropped, which is what a 2D ground robot needs.
- :func:`fit_rigid_2d`: the least-squares 2D rotation + translation (Umeyama/Kabsch without scale)
  taking points ``src`` onto ``dst``; used to find odom -> ENU from an episode's odometry track
  and its GPS track sampled at the same ticks. GPS and odometry live in different frames (ENU vs.
  the odometry's arbitrary start frame), so an ENU point can only be expressed in the robot frame
  after this rotation is known.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

WGS84_A_M = 6_378_137.0
WGS84_F = 1 / 298.257223563
WGS84_E2 = WGS84_F * (2 - WGS84_F)


def _ecef(lat_rad: np.ndarray, lon_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = WGS84_A_M / np.sqrt(1 - WGS84_E2 * np.sin(lat_rad) ** 2)
    return (n * np.cos(lat_rad) * np.cos(lon_rad), n * np.cos(lat_rad) * np.sin(lon_rad),
            n * (1 - WGS84_E2) * np.sin(lat_rad))


def wgs84_to_enu(lat_deg: np.ndarray, lon_deg: np.ndarray, lat0_deg: float, lon0_deg: float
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
    ``spread_m`` the RMS distance of ``src`` from its centroid (how well the rotation is observed)."""

    theta_rad: float
    tx_m: float
    ty_m: float
    rms_m: float
    spread_m: float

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
    return Rigid2D(theta, float(tx), float(ty), float(np.sqrt(np.mean(rx ** 2 + ry ** 2))),
                   float(np.sqrt(np.mean(px ** 2 + py ** 2))))


def in_robot_frame(x0_m, y0_m, yaw0_rad, x_m, y_m) -> tuple[np.ndarray, np.ndarray]:
    """Odom-frame points (x, y) in the robot frame at pose (x0, y0, yaw0) (REP-103; arrays broadcast)."""
    c, s = np.cos(yaw0_rad), np.sin(yaw0_rad)
    dx, dy = np.asarray(x_m) - x0_m, np.asarray(y_m) - y0_m
    return c * dx + s * dy, -s * dx + c * dy


def relative_poses(x0_m, y0_m, yaw0_rad, x_m, y_m, yaw_rad) -> np.ndarray:
    """Odom-frame poses (x, y, yaw) in the robot frame at pose (x0, y0, yaw0): array (..., 3) of
    (dx, dy, dθ) with dθ = yaw - yaw0 (the caller keeps yaw continuous with yaw0)."""
    dx, dy = in_robot_frame(x0_m, y0_m, yaw0_rad, x_m, y_m)
    return np.stack([dx, dy, np.asarray(yaw_rad) - yaw0_rad], axis=-1)
