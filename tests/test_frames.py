"""Frame boundary: ENU/NED, FLU/FRD, quaternion order, Euler angles and the PX4 map projection."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from offboard import frames
from offboard.frames import GeodeticPoint

finite = st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
unit_quat = (
    st.tuples(*[st.floats(-1.0, 1.0, allow_nan=False)] * 4)
    .filter(lambda q: np.linalg.norm(q) > 0.1)
    .map(lambda q: np.array(q) / np.linalg.norm(q))
)
rotation = unit_quat.map(lambda q: Rotation.from_quat(q).as_matrix())
lat = st.floats(-80.0, 80.0, allow_nan=False)
lon = st.floats(-179.0, 179.0, allow_nan=False)
alt = st.floats(-100.0, 3000.0, allow_nan=False)
geo = st.builds(GeodeticPoint, lat, lon, alt)
offset = st.tuples(*[st.floats(-2000.0, 2000.0, allow_nan=False)] * 2,
                   st.floats(-100.0, 100.0, allow_nan=False)).map(np.array)


# --------------------------------------------------------------------------- round trips
@given(vec3)
def test_world_and_body_vector_round_trips(v):
    np.testing.assert_allclose(frames.ned_to_enu(frames.enu_to_ned(v)), v, rtol=0, atol=0)
    np.testing.assert_allclose(frames.frd_to_flu(frames.flu_to_frd(v)), v, rtol=0, atol=0)
    np.testing.assert_allclose(frames.omega_frd_to_flu(frames.omega_flu_to_frd(v)), v)


@given(rotation)
def test_attitude_round_trips(R_enu_flu):
    R_ned_frd = frames.R_ned_frd_from_R_enu_flu(R_enu_flu)
    np.testing.assert_allclose(R_ned_frd.T @ R_ned_frd, np.eye(3), atol=1e-12)
    assert np.linalg.det(R_ned_frd) == pytest.approx(1.0)
    np.testing.assert_allclose(frames.R_enu_flu_from_R_ned_frd(R_ned_frd), R_enu_flu, atol=1e-12)
    q = frames.q_ned_frd_from_R_enu_flu(R_enu_flu)
    assert q[0] >= 0.0 and np.linalg.norm(q) == pytest.approx(1.0)
    np.testing.assert_allclose(frames.R_enu_flu_from_q_ned_frd(q), R_enu_flu, atol=1e-9)
    roll, pitch, yaw = frames.euler_ned_frd_from_R_enu_flu(R_enu_flu)
    np.testing.assert_allclose(frames.R_enu_flu_from_euler_ned_frd(roll, pitch, yaw), R_enu_flu,
                               atol=1e-9)


@pytest.mark.parametrize("pitch", [math.pi / 2, -math.pi / 2])
def test_euler_at_gimbal_lock_still_reproduces_the_attitude(pitch):
    R_enu_flu = frames.R_enu_flu_from_euler_ned_frd(0.3, pitch, -1.1)
    roll, pitch_back, yaw = frames.euler_ned_frd_from_R_enu_flu(R_enu_flu)
    assert roll == 0.0 and pitch_back == pytest.approx(pitch)
    np.testing.assert_allclose(frames.R_enu_flu_from_euler_ned_frd(roll, pitch_back, yaw),
                               R_enu_flu, atol=1e-9)


@given(unit_quat)
def test_quaternion_order_round_trip(q):
    np.testing.assert_array_equal(frames.quat_xyzw_to_wxyz(frames.quat_wxyz_to_xyzw(q)), q)
    assert frames.quat_wxyz_to_xyzw(q)[3] == q[0]


@given(rotation, vec3)
def test_attitude_conversion_commutes_with_vector_conversion(R_enu_flu, v_flu):
    """R_ned_frd v_frd must be the NED form of R_enu_flu v_flu: the same physical vector."""
    lhs = frames.R_ned_frd_from_R_enu_flu(R_enu_flu) @ frames.flu_to_frd(v_flu)
    np.testing.assert_allclose(lhs, frames.enu_to_ned(R_enu_flu @ v_flu), atol=1e-8)


@given(rotation, vec3)
def test_angular_velocity_conversion_matches_attitude_kinematics(R_enu_flu, w):
    """Ṙ = R ω^ in both conventions: (R_ned_frd)˙ = R_ned_frd (ω_frd)^ with ω_frd from ω_flu."""
    def hat(x):
        return np.array([[0, -x[2], x[1]], [x[2], 0, -x[0]], [-x[1], x[0], 0]])
    R_dot_enu = R_enu_flu @ hat(w)
    R_dot_ned = frames.T_NED_ENU @ R_dot_enu @ frames.T_FRD_FLU
    expected = frames.R_ned_frd_from_R_enu_flu(R_enu_flu) @ hat(frames.omega_flu_to_frd(w))
    np.testing.assert_allclose(R_dot_ned, expected, atol=1e-6 * (1 + np.abs(w).max()))


@given(st.floats(-10.0, 10.0, allow_nan=False))
def test_yaw_round_trip(yaw):
    back = frames.yaw_enu_from_yaw_ned(frames.yaw_ned_from_yaw_enu(yaw))
    assert math.cos(back - yaw) == pytest.approx(1.0)
    assert -math.pi <= back < math.pi


# --------------------------------------------------------------------------- signs
def test_positive_flu_yaw_rate_is_negative_frd_yaw_rate():
    w_frd = frames.omega_flu_to_frd([0.1, 0.2, 0.5])
    assert w_frd[2] == -0.5 and w_frd[1] == -0.2 and w_frd[0] == 0.1


def test_north_up_east_components():
    north_enu = np.array([0.0, 1.0, 0.0])
    np.testing.assert_array_equal(frames.enu_to_ned(north_enu), [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(frames.enu_to_ned([1.0, 0.0, 0.0]), [0.0, 1.0, 0.0])
    np.testing.assert_array_equal(frames.enu_to_ned([0.0, 0.0, 2.0]), [0.0, 0.0, -2.0])
    np.testing.assert_array_equal(frames.flu_to_frd([0.0, 1.0, 0.0]), [0.0, -1.0, 0.0])


def test_vehicle_facing_east_has_ned_yaw_90_deg():
    R_enu_flu = np.eye(3)  # body forward = east, left = north, up = up
    roll, pitch, yaw = frames.euler_ned_frd_from_R_enu_flu(R_enu_flu)
    assert (roll, pitch) == pytest.approx((0.0, 0.0), abs=1e-12)
    assert yaw == pytest.approx(math.pi / 2)
    assert frames.yaw_ned_from_yaw_enu(0.0) == pytest.approx(math.pi / 2)
    # MAVLink quaternion of a 90° rotation about NED down: (cos 45°, 0, 0, sin 45°).
    np.testing.assert_allclose(frames.q_ned_frd_from_R_enu_flu(R_enu_flu),
                               [math.sqrt(0.5), 0.0, 0.0, math.sqrt(0.5)], atol=1e-12)


def test_vehicle_facing_north_is_identity_in_ned():
    R_enu_flu = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    np.testing.assert_allclose(frames.R_ned_frd_from_R_enu_flu(R_enu_flu), np.eye(3), atol=1e-12)
    np.testing.assert_allclose(frames.q_ned_frd_from_R_enu_flu(R_enu_flu), [1, 0, 0, 0], atol=1e-12)


def test_nose_up_pitch_is_positive_in_both_conventions():
    # Nose up while facing east: FLU pitch about +y(left) is negative; PX4 pitch is positive.
    R_enu_flu = Rotation.from_euler("y", -10, degrees=True).as_matrix()
    _, pitch, _ = frames.euler_ned_frd_from_R_enu_flu(R_enu_flu)
    assert pitch == pytest.approx(math.radians(10))
    assert (R_enu_flu @ [1, 0, 0])[2] > 0  # the nose points up


# --------------------------------------------------------------------------- geodetic
@settings(max_examples=50)
@given(geo, offset)
def test_geodetic_round_trip(origin, p_enu):
    back = frames.geodetic_to_enu(frames.enu_to_geodetic(p_enu, origin), origin)
    np.testing.assert_allclose(back, p_enu, atol=1e-6)


def test_projection_axes_and_scale():
    origin = GeodeticPoint(47.397742, 8.545594, 488.0)  # PX4 SITL default home
    one_deg_m = math.radians(1.0) * frames.EARTH_RADIUS_M
    north = frames.geodetic_to_enu(GeodeticPoint(47.397742 + 1e-4, 8.545594, 500.0), origin)
    np.testing.assert_allclose(north, [0.0, 1e-4 * one_deg_m, 12.0], atol=1e-6)
    east = frames.geodetic_to_enu(GeodeticPoint(47.397742, 8.545594 + 1e-4, 488.0), origin)
    assert east[0] == pytest.approx(1e-4 * one_deg_m * math.cos(math.radians(47.397742)),
                                    rel=1e-6)
    assert abs(east[1]) < 1e-3 and east[2] == 0.0


@settings(max_examples=30)
@given(geo, st.floats(0.0, 2 * math.pi), st.floats(0.0, 500.0))
def test_two_vehicles_10m_apart_stay_10m_apart(mission_origin, bearing, dist_from_origin):
    """Vehicles whose EKF origins are 10 m apart, both at their own local (0, 0, −2) NED,
    come out 10 m apart in the mission frame (and 2 m above their origins)."""
    base_enu = np.array([dist_from_origin * math.cos(bearing),
                         dist_from_origin * math.sin(bearing), 0.0])
    origin_a = frames.enu_to_geodetic(base_enu, mission_origin)
    origin_b = frames.enu_to_geodetic(base_enu + [10.0 * math.sin(bearing),
                                                  10.0 * math.cos(bearing), 0.0],
                                      mission_origin)
    p_a = frames.local_ned_to_mission_enu([0.0, 0.0, -2.0], origin_a, mission_origin)
    p_b = frames.local_ned_to_mission_enu([0.0, 0.0, -2.0], origin_b, mission_origin)
    assert np.linalg.norm(p_b - p_a) == pytest.approx(10.0, abs=1e-6)
    assert p_a[2] == pytest.approx(2.0) and p_b[2] == pytest.approx(2.0)
    # Moving vehicle b by the mission-frame offset in its own local frame puts it at a, up
    # to the rotation between the two tangent planes (≈ d tan(lat) / R for origins d apart).
    step_ned = frames.enu_to_ned(p_a - p_b)
    p_b2 = frames.local_ned_to_mission_enu(step_ned + [0, 0, -2.0], origin_b, mission_origin)
    d = dist_from_origin + 10.0
    tilt = 2.0 * d * (1.0 + math.tan(math.radians(abs(mission_origin.lat_deg))))
    np.testing.assert_allclose(p_b2, p_a, atol=1e-6 + 10.0 * tilt / frames.EARTH_RADIUS_M)


@given(geo, offset)
def test_mission_to_local_is_inverse(mission_origin, p_enu):
    ekf_origin = frames.enu_to_geodetic([30.0, -40.0, 5.0], mission_origin)
    p_ned = frames.mission_enu_to_local_ned(p_enu, ekf_origin, mission_origin)
    np.testing.assert_allclose(frames.local_ned_to_mission_enu(p_ned, ekf_origin, mission_origin),
                               p_enu, atol=1e-6)


def test_geodetic_from_mavlink_integers():
    p = GeodeticPoint.from_mavlink(473977420, 85455940, 488000)
    assert (p.lat_deg, p.lon_deg, p.alt_m) == pytest.approx((47.397742, 8.545594, 488.0))


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("call", "needle"),
    [
        (lambda: frames.enu_to_ned([1.0, 2.0]), "v_enu"),
        (lambda: frames.ned_to_enu([1.0, np.nan, 0.0]), "v_ned"),
        (lambda: frames.omega_flu_to_frd([np.inf, 0, 0]), "v_flu"),
        (lambda: frames.R_ned_frd_from_R_enu_flu(np.eye(2)), "R_enu_flu"),
        (lambda: frames.R_enu_flu_from_q_ned_frd([0, 0, 0, 0]), "q_ned_frd_wxyz"),
        (lambda: frames.R_enu_flu_from_q_ned_frd([1, 0, 0]), "q_ned_frd_wxyz"),
        (lambda: GeodeticPoint(91.0, 0.0, 0.0), "lat_deg"),
        (lambda: GeodeticPoint(0.0, float("nan"), 0.0), "lon_deg"),
        (lambda: frames.yaw_ned_from_yaw_enu(float("nan")), "yaw_enu"),
        (lambda: frames.local_ned_to_mission_enu(np.zeros((2, 3)), GeodeticPoint(0, 0, 0),
                                                 GeodeticPoint(0, 0, 0)), "p_local_ned"),
    ],
)
def test_bad_input_names_the_argument(call, needle):
    with pytest.raises(ValueError, match=needle):
        call()


def test_stacks_of_vectors_and_rotations():
    v = np.arange(12.0).reshape(4, 3)
    np.testing.assert_array_equal(frames.enu_to_ned(v)[:, 0], v[:, 1])
    Rs = Rotation.random(5, random_state=1).as_matrix()
    np.testing.assert_allclose(frames.R_enu_flu_from_R_ned_frd(frames.R_ned_frd_from_R_enu_flu(Rs)),
                               Rs, atol=1e-12)


# --------------------------------------------------------------------------- closed forms vs SciPy
def _scipy_R_enu_flu(q_wxyz):
    R_ned_frd = Rotation.from_quat(q_wxyz, scalar_first=True).as_matrix()
    return frames.R_enu_flu_from_R_ned_frd(R_ned_frd)


@given(unit_quat, st.floats(0.2, 5.0))
def test_closed_form_quaternion_to_matrix_matches_scipy(q, scale):
    np.testing.assert_allclose(frames.R_enu_flu_from_q_ned_frd(scale * q), _scipy_R_enu_flu(q),
                               rtol=0, atol=1e-14)


@given(rotation)
def test_closed_form_matrix_to_quaternion_matches_scipy(R_enu_flu):
    expected = Rotation.from_matrix(frames.R_ned_frd_from_R_enu_flu(R_enu_flu)).as_quat(
        canonical=True, scalar_first=True)
    np.testing.assert_allclose(frames.q_ned_frd_from_R_enu_flu(R_enu_flu), expected, atol=1e-12)


@pytest.mark.parametrize("rotvec", [(0, 0, 0), (math.pi, 0, 0), (0, math.pi, 0), (0, 0, math.pi),
                                    (0, -math.pi, 0), (2.0, -1.0, 0.5), (0, 0, -3.1)])
def test_closed_form_quaternion_special_rotations_match_scipy(rotvec):
    """Identity and half turns (w = 0: every Shepperd branch and the canonical sign rule)."""
    R_ned_frd = Rotation.from_rotvec(rotvec).as_matrix()
    R_enu_flu = frames.R_enu_flu_from_R_ned_frd(R_ned_frd)
    expected = Rotation.from_matrix(R_ned_frd).as_quat(canonical=True, scalar_first=True)
    q = frames.q_ned_frd_from_R_enu_flu(R_enu_flu)
    np.testing.assert_allclose(q, expected, atol=1e-12)
    np.testing.assert_allclose(frames.R_enu_flu_from_q_ned_frd(q), R_enu_flu, atol=1e-12)


def test_closed_form_quaternions_on_stacks():
    rots = Rotation.random(7, random_state=3)
    q = rots.as_quat(canonical=True, scalar_first=True)
    R_enu_flu = frames.R_enu_flu_from_R_ned_frd(rots.as_matrix())
    np.testing.assert_allclose(frames.R_enu_flu_from_q_ned_frd(q.reshape(7, 1, 4)),
                               R_enu_flu.reshape(7, 1, 3, 3), atol=1e-14)
    np.testing.assert_allclose(frames.q_ned_frd_from_R_enu_flu(R_enu_flu), q, atol=1e-12)


@given(geo, offset, offset)
def test_local_to_mission_equals_reproject_then_project(ekf_origin, p_local_enu, base_enu):
    mission_origin = frames.enu_to_geodetic(base_enu, ekf_origin)
    p_ned = frames.enu_to_ned(p_local_enu)
    expected = frames.geodetic_to_enu(frames.enu_to_geodetic(p_local_enu, ekf_origin),
                                      mission_origin)
    np.testing.assert_allclose(frames.local_ned_to_mission_enu(p_ned, ekf_origin, mission_origin),
                               expected, rtol=0, atol=1e-8)


@given(vec3, unit_quat, geo, offset)
def test_float_forms_equal_the_array_forms(v, q, origin, d_enu):
    """The receive path's float forms (`*_xyz`, `*_rows`) give the array forms' values."""
    n, e, d = v.tolist()
    assert frames.ned_to_enu_xyz(n, e, d) == tuple(frames.ned_to_enu(v).tolist())
    assert frames.frd_to_flu_xyz(n, e, d) == tuple(frames.frd_to_flu(v).tolist())
    assert frames.flu_to_frd_xyz(n, e, d) == tuple(frames.flu_to_frd(v).tolist())
    R = np.array(frames.R_enu_flu_rows_from_q_ned_frd(*q.tolist()))
    np.testing.assert_array_equal(R, frames.R_enu_flu_from_q_ned_frd(q))
    ekf = frames.enu_to_geodetic(d_enu, origin)
    assert frames.local_ned_to_mission_enu_xyz(n, e, d, ekf, origin) == tuple(
        frames.local_ned_to_mission_enu(v, ekf, origin).tolist())
