"""Frame, attitude and geodetic conversions at the MAVLink boundary — the only place for them.

coopmav works in local ENU (x east, y north, z up) with FLU bodies (forward, left, up);
PX4/MAVLink work in NED with FRD bodies. Both pairs are related by fixed, self-inverse
permutation/sign matrices::

    v_ned = T_NED_ENU v_enu,   T_NED_ENU = [[0, 1, 0], [1, 0, 0], [0, 0, -1]]
    v_frd = T_FRD_FLU v_flu,   T_FRD_FLU = diag(1, -1, -1)

so an attitude R_enu_flu (maps FLU vectors to ENU) is R_ned_frd = T_NED_ENU R_enu_flu T_FRD_FLU.
Quaternions appear only here: MAVLink orders them (w, x, y, z), SciPy (x, y, z, w). The
MAVLink attitude quaternion (ATTITUDE_QUATERNION.q, SET_ATTITUDE_TARGET.q) is the attitude of
FRD relative to NED, i.e. it rotates FRD vectors into NED.

Geodetic positions map to a local tangent plane by the spherical azimuthal equidistant
projection PX4 uses (``MapProjection::project`` / ``reproject`` in PX4 ``src/lib/geo/geo.cpp``,
Earth radius ``CONSTANTS_RADIUS_OF_EARTH`` = 6 371 000 m); altitudes are differences along the
local up axis. This is how each vehicle's own EKF origin is placed in the mission frame
(`local_ned_to_mission_enu`). ``sitl_mock.geo`` holds the mock's copy (the other side of the
wire imports nothing of this package); both are checked against what a real PX4 SITL reported
(``tests/data/px4_projection.json``, ``tests/test_px4_projection.py``).

Vector functions accept one vector (3,) or a stack (..., 3); rotation functions accept (3, 3)
or (..., 3, 3). Non-finite or mis-shaped input raises ValueError naming the argument.
The ``*_xyz`` / ``*_rows`` forms take and return one vector's (one attitude's) Python floats
without checks, for a caller that checked them (the link's receive path, thousands a second:
a (3,) array's checks and product cost several times the arithmetic).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

EARTH_RADIUS_M = 6_371_000.0
"""Spherical Earth radius of PX4's map projection (``CONSTANTS_RADIUS_OF_EARTH``,
``src/lib/geo/geo.h``), m."""

T_NED_ENU = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""Maps ENU vector components to NED (and, being its own inverse, NED to ENU)."""
T_NED_ENU.flags.writeable = False

T_FRD_FLU = np.diag([1.0, -1.0, -1.0])
"""Maps FLU vector components to FRD (and FRD to FLU)."""
T_FRD_FLU.flags.writeable = False

Array = NDArray[np.float64]


def _all_finite(arr: Array) -> bool:
    """No NaN/inf in arr (one vector on Python floats: several times faster than numpy)."""
    if arr.ndim == 1:
        return all(map(math.isfinite, arr.tolist()))
    return bool(np.all(np.isfinite(arr)))


def _vectors(name: str, value: ArrayLike) -> Array:
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0 or arr.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (3,) or (..., 3), got {arr.shape}")
    if not _all_finite(arr):
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def _rotations(name: str, value: ArrayLike) -> Array:
    arr = np.asarray(value, dtype=float)
    if arr.ndim < 2 or arr.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must have shape (3, 3) or (..., 3, 3), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return arr


# --------------------------------------------------------------------------- vectors
def enu_to_ned(v_enu: ArrayLike) -> Array:
    """World vector(s) ENU → NED: (e, n, u) → (n, e, −u). Shape (3,) or (..., 3)."""
    v = _vectors("v_enu", v_enu)
    return v @ T_NED_ENU.T


def ned_to_enu(v_ned: ArrayLike) -> Array:
    """World vector(s) NED → ENU: (n, e, d) → (e, n, −d). Shape (3,) or (..., 3)."""
    v = _vectors("v_ned", v_ned)
    return v @ T_NED_ENU.T


def ned_to_enu_xyz(n: float, e: float, d: float) -> tuple[float, float, float]:
    """One world vector NED → ENU on floats (checked finite by the caller): (e, n, −d)."""
    return e, n, -d


def flu_to_frd_xyz(f: float, l: float, u: float) -> tuple[float, float, float]:  # noqa: E741
    """One body vector (or angular rate) FLU → FRD on floats (checked finite by the caller):
    (f, −l, −u)."""
    return f, -l, -u


def frd_to_flu_xyz(f: float, r: float, d: float) -> tuple[float, float, float]:
    """One body vector (or angular rate) FRD → FLU on floats (checked finite by the caller):
    (f, −r, −d)."""
    return f, -r, -d


def flu_to_frd(v_flu: ArrayLike) -> Array:
    """Body vector(s) FLU → FRD: (f, l, u) → (f, −l, −u); also angular rates. (3,) or (..., 3)."""
    v = _vectors("v_flu", v_flu)
    return v @ T_FRD_FLU.T


def frd_to_flu(v_frd: ArrayLike) -> Array:
    """Body vector(s) FRD → FLU: (f, r, d) → (f, −r, −d); also angular rates. (3,) or (..., 3)."""
    v = _vectors("v_frd", v_frd)
    return v @ T_FRD_FLU.T


def omega_flu_to_frd(omega_flu: ArrayLike) -> Array:
    """Angular velocity of the body relative to the world, FLU components → FRD, rad/s.

    A positive (counter-clockwise seen from above) yaw rate in FLU is a negative yaw rate
    in FRD; roll rates are equal. Shape (3,) or (..., 3).
    """
    return flu_to_frd(omega_flu)


def omega_frd_to_flu(omega_frd: ArrayLike) -> Array:
    """Angular velocity of the body relative to the world, FRD components → FLU, rad/s."""
    return frd_to_flu(omega_frd)


# --------------------------------------------------------------------------- attitudes
def R_ned_frd_from_R_enu_flu(R_enu_flu: ArrayLike) -> Array:
    """Attitude of FLU relative to ENU (maps FLU → ENU) → attitude of FRD relative to NED."""
    R = _rotations("R_enu_flu", R_enu_flu)
    return T_NED_ENU @ R @ T_FRD_FLU


def R_enu_flu_from_R_ned_frd(R_ned_frd: ArrayLike) -> Array:
    """Attitude of FRD relative to NED (maps FRD → NED) → attitude of FLU relative to ENU."""
    R = _rotations("R_ned_frd", R_ned_frd)
    return T_NED_ENU @ R @ T_FRD_FLU


def quat_wxyz_to_xyzw(q_wxyz: ArrayLike) -> Array:
    """Quaternion(s) in MAVLink order (w, x, y, z) → SciPy order (x, y, z, w). (4,) or (..., 4)."""
    q = _quaternions("q_wxyz", q_wxyz)
    return np.concatenate([q[..., 1:], q[..., :1]], axis=-1)


def quat_xyzw_to_wxyz(q_xyzw: ArrayLike) -> Array:
    """Quaternion(s) in SciPy order (x, y, z, w) → MAVLink order (w, x, y, z). (4,) or (..., 4)."""
    q = _quaternions("q_xyzw", q_xyzw)
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def _quaternions(name: str, value: ArrayLike) -> Array:
    q = np.asarray(value, dtype=float)
    if q.ndim == 0 or q.shape[-1] != 4:
        raise ValueError(f"{name} must have shape (4,) or (..., 4), got {q.shape}")
    if not _all_finite(q):
        raise ValueError(f"{name} contains NaN or inf")
    if (float(q @ q) < 1e-12 if q.ndim == 1
            else bool(np.any(np.einsum("...i,...i", q, q) < 1e-12))):
        raise ValueError(f"{name} has (near) zero norm: not an attitude")
    return q


def q_ned_frd_from_R_enu_flu(R_enu_flu: ArrayLike) -> Array:
    """Attitude R_enu_flu → MAVLink quaternion (w, x, y, z) of FRD relative to NED, unit, in
    SciPy's canonical sign (w > 0, or the first non-zero of x, y, z > 0 when w = 0).

    Closed form (Shepperd): for R = R_ned_frd the symmetric matrix K with rows
    (1 + tr R, R21 − R12, R02 − R20, R10 − R01), (R21 − R12, 1 + R00 − R11 − R22, R01 + R10,
    R02 + R20), ... is 4 q qᵀ, so the row of its largest diagonal entry, normalised, is ±q
    without cancellation. (3, 3) or (..., 3, 3) → (4,) or (..., 4).
    """
    m = R_ned_frd_from_R_enu_flu(R_enu_flu)
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    a, b, c = m21 - m12, m02 - m20, m10 - m01
    d, e, f = m01 + m10, m02 + m20, m12 + m21
    K = np.stack([np.stack([1.0 + m00 + m11 + m22, a, b, c], -1),
                  np.stack([a, 1.0 + m00 - m11 - m22, d, e], -1),
                  np.stack([b, d, 1.0 - m00 + m11 - m22, f], -1),
                  np.stack([c, e, f, 1.0 - m00 - m11 + m22], -1)], -2)
    k = np.argmax(np.diagonal(K, axis1=-2, axis2=-1), axis=-1)
    q = np.take_along_axis(K, k[..., None, None], axis=-2)[..., 0, :]
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    lead = np.where(q[..., :1] != 0.0, q[..., :1],
                    np.take_along_axis(q, np.argmax(q[..., 1:] != 0.0, axis=-1)[..., None] + 1,
                                       axis=-1))
    return np.where(lead < 0.0, -q, q)


def R_enu_flu_from_q_ned_frd(q_ned_frd_wxyz: ArrayLike) -> Array:
    """MAVLink quaternion (w, x, y, z) of FRD relative to NED (normalised here) → R_enu_flu.

    Closed form: with s = 2/‖q‖², R_ned_frd = I + s (w [v]× + [v]×²) for v = (x, y, z), i.e.
    R00 = 1 − s(y² + z²), R01 = s(xy − wz), ...; R_enu_flu = T_NED_ENU R_ned_frd T_FRD_FLU
    swaps its first two rows and flips the signs of row 3 and columns 2, 3.
    (4,) → (3, 3); (..., 4) → (..., 3, 3).
    """
    q = _quaternions("q_ned_frd_wxyz", q_ned_frd_wxyz)
    if q.ndim == 1:
        return np.array(R_enu_flu_rows_from_q_ned_frd(*q.tolist()))
    rows = R_enu_flu_rows_from_q_ned_frd(*np.moveaxis(q, -1, 0))
    return np.stack([np.stack(r, -1) for r in rows], -2)


def R_enu_flu_rows_from_q_ned_frd(w, x, y, z):
    """`R_enu_flu_from_q_ned_frd`'s closed form on the components (floats, checked by the
    caller: finite, norm not near zero; or arrays): R_enu_flu's three rows as tuples."""
    s = 2.0 / (w * w + x * x + y * y + z * z)
    xx, yy, zz = s * x * x, s * y * y, s * z * z
    xy, xz, yz = s * x * y, s * x * z, s * y * z
    wx, wy, wz = s * w * x, s * w * y, s * w * z
    return ((xy + wz, xx + zz - 1.0, wx - yz),  # row 1 of R_ned_frd, columns 2 and 3 negated
            (1.0 - yy - zz, wz - xy, -xz - wy),  # row 0
            (wy - xz, yz + wx, 1.0 - xx - yy))  # −row 2, columns 2 and 3 negated


def R_enu_flu_from_euler_ned_frd(roll: float, pitch: float, yaw: float) -> Array:
    """MAVLink ATTITUDE Euler angles (rad; FRD relative to NED, yaw–pitch–roll intrinsic
    z-y'-x'', yaw 0 = north, positive clockwise seen from above) → R_enu_flu (3, 3)."""
    angles = _vectors("euler (roll, pitch, yaw)", [yaw, pitch, roll])
    R_ned_frd = Rotation.from_euler("ZYX", angles).as_matrix()
    return R_enu_flu_from_R_ned_frd(R_ned_frd)


def euler_ned_frd_from_R_enu_flu(R_enu_flu: ArrayLike) -> tuple[float, float, float]:
    """R_enu_flu (3, 3) → (roll, pitch, yaw) of FRD relative to NED in rad, as MAVLink ATTITUDE.

    Pitch is in [−π/2, π/2]; at gimbal lock (pitch = ±π/2) roll is set to 0 and the whole
    rotation about the vertical goes into yaw.
    """
    R = R_ned_frd_from_R_enu_flu(R_enu_flu)
    if R.shape != (3, 3):
        raise ValueError(f"R_enu_flu must have shape (3, 3), got {R.shape}")
    cos_pitch = math.hypot(R[0, 0], R[1, 0])
    pitch = math.atan2(-R[2, 0], cos_pitch)
    if cos_pitch > 1e-9:
        return math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])
    return 0.0, pitch, math.atan2(-R[0, 1], R[1, 1])


def _wrap_pi(angle: float) -> float:
    """Angle wrapped to [−π, π)."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


def yaw_ned_from_yaw_enu(yaw_enu: float) -> float:
    """Heading of the body x axis: ENU yaw (from east, counter-clockwise) → NED yaw (from
    north, clockwise), rad in [−π, π). Facing east: ENU 0 ↔ NED π/2."""
    if not math.isfinite(yaw_enu):
        raise ValueError("yaw_enu must be finite")
    return _wrap_pi(0.5 * math.pi - yaw_enu)


def yaw_enu_from_yaw_ned(yaw_ned: float) -> float:
    """Heading of the body x axis: NED yaw → ENU yaw, rad in [−π, π) (the map is an involution)."""
    if not math.isfinite(yaw_ned):
        raise ValueError("yaw_ned must be finite")
    return _wrap_pi(0.5 * math.pi - yaw_ned)


# --------------------------------------------------------------------------- geodetic
@dataclass(frozen=True)
class GeodeticPoint:
    """A WGS-84 position: latitude/longitude in degrees (as MAVLink's ``lat``·1e−7), altitude
    AMSL in metres. Used for mission origins and for each vehicle's EKF origin. Latitude in
    [−90, 90] and longitude in [−180, 180], the origins PX4's EKF accepts
    (``checkLatLonValidity``, ``src/modules/ekf2/EKF/ekf_helper.cpp``)."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def __post_init__(self) -> None:
        for name in ("lat_deg", "lon_deg", "alt_m"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"GeodeticPoint.{name} must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if not -90.0 <= self.lat_deg <= 90.0:
            raise ValueError(f"GeodeticPoint.lat_deg must be in [-90, 90], got {self.lat_deg}")
        if not -180.0 <= self.lon_deg <= 180.0:
            raise ValueError(f"GeodeticPoint.lon_deg must be in [-180, 180], got {self.lon_deg}")

    @classmethod
    def from_mavlink(cls, lat_e7: int, lon_e7: int, alt_mm: int) -> GeodeticPoint:
        """From MAVLink integer fields (GPS_GLOBAL_ORIGIN, HOME_POSITION): degE7, degE7, mm."""
        return cls(lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3)


def _project(lat: float, lon: float, lat0: float, lon0: float) -> tuple[float, float]:
    """PX4 ``MapProjection::project``: (lat, lon) about (lat0, lon0), radians → (north, east) m."""
    sin_lat, cos_lat = math.sin(lat), math.cos(lat)
    sin_lat0, cos_lat0 = math.sin(lat0), math.cos(lat0)
    cos_dlon = math.cos(lon - lon0)
    c = math.acos(min(1.0, max(-1.0, sin_lat0 * sin_lat + cos_lat0 * cos_lat * cos_dlon)))
    k = c / math.sin(c) if c > 0.0 else 1.0
    return (k * (cos_lat0 * sin_lat - sin_lat0 * cos_lat * cos_dlon) * EARTH_RADIUS_M,
            k * cos_lat * math.sin(lon - lon0) * EARTH_RADIUS_M)


def _reproject(north: float, east: float, lat0: float, lon0: float) -> tuple[float, float]:
    """PX4 ``MapProjection::reproject``: (north, east) m about (lat0, lon0) → (lat, lon)
    radians (longitude not wrapped)."""
    x, y = north / EARTH_RADIUS_M, east / EARTH_RADIUS_M
    c = math.hypot(x, y)
    if c == 0.0:
        return lat0, lon0
    sin_c, cos_c = math.sin(c), math.cos(c)
    sin_lat0, cos_lat0 = math.sin(lat0), math.cos(lat0)
    return (math.asin(min(1.0, max(-1.0, cos_c * sin_lat0 + x * sin_c * cos_lat0 / c))),
            lon0 + math.atan2(y * sin_c, c * cos_lat0 * cos_c - x * sin_lat0 * sin_c))


def _radians(point: GeodeticPoint) -> tuple[float, float]:
    return math.radians(point.lat_deg), math.radians(point.lon_deg)


def geodetic_to_enu(point: GeodeticPoint, origin: GeodeticPoint) -> Array:
    """Position of ``point`` in the local ENU frame about ``origin`` (PX4
    ``MapProjection::project``: azimuthal equidistant on a sphere), m, shape (3,)."""
    north, east = _project(*_radians(point), *_radians(origin))
    return np.array([east, north, point.alt_m - origin.alt_m])


def enu_to_geodetic(p_enu: ArrayLike, origin: GeodeticPoint) -> GeodeticPoint:
    """Inverse of `geodetic_to_enu` (PX4 ``MapProjection::reproject``, longitude wrapped to
    [−180, 180)): p_enu (3,) m → point."""
    east, north, up = _vectors("p_enu", p_enu).reshape(3)
    lat, lon = _reproject(north, east, *_radians(origin))
    lon_deg = (math.degrees(lon) + 180.0) % 360.0 - 180.0
    return GeodeticPoint(math.degrees(lat), lon_deg, origin.alt_m + float(up))


def local_ned_to_mission_enu(
    p_local_ned: ArrayLike, ekf_origin: GeodeticPoint, mission_origin: GeodeticPoint
) -> Array:
    """A vehicle's LOCAL_POSITION_NED (relative to its own EKF origin) → mission ENU, m (3,).

    The local point is reprojected to latitude/longitude about ``ekf_origin`` and projected
    about ``mission_origin``, so vehicles with different EKF origins share one frame.
    Velocities need only `ned_to_enu` (the two tangent planes differ by a rotation of
    order distance / Earth radius, < 2e-6 rad for origins 10 km apart).
    """
    p = _vectors("p_local_ned", p_local_ned)
    if p.shape != (3,):
        raise ValueError(f"p_local_ned must have shape (3,), got {p.shape}")
    north, east, down = p.tolist()
    return np.array(local_ned_to_mission_enu_xyz(north, east, down, ekf_origin, mission_origin))


def local_ned_to_mission_enu_xyz(north: float, east: float, down: float,
                                 ekf_origin: GeodeticPoint, mission_origin: GeodeticPoint
                                 ) -> tuple[float, float, float]:
    """`local_ned_to_mission_enu` on floats (checked finite by the caller): (e, n, u) m."""
    lat, lon = _reproject(north, east, *_radians(ekf_origin))
    north, east = _project(lat, lon, *_radians(mission_origin))
    return east, north, ekf_origin.alt_m - down - mission_origin.alt_m


def mission_enu_to_local_ned(
    p_mission_enu: ArrayLike, ekf_origin: GeodeticPoint, mission_origin: GeodeticPoint
) -> Array:
    """Inverse of `local_ned_to_mission_enu`: mission ENU → the vehicle's local NED, m (3,)."""
    p = _vectors("p_mission_enu", p_mission_enu)
    if p.shape != (3,):
        raise ValueError(f"p_mission_enu must have shape (3,), got {p.shape}")
    return enu_to_ned(geodetic_to_enu(enu_to_geodetic(p, mission_origin), ekf_origin))
