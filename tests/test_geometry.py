"""Tests for common.geometry (conventions are documented in that module)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from common.geometry import (
    adjoint,
    matrix_from_quat,
    orientation_error,
    pos_quat_from_se3,
    quat_conjugate,
    quat_exp,
    quat_from_axis_angle,
    quat_from_matrix,
    quat_from_rpy,
    quat_log,
    quat_multiply,
    quat_normalize,
    rpy_from_quat,
    se3_exp,
    se3_from_pos_quat,
    se3_inverse,
    se3_log,
    skew,
    slerp,
    so3_exp,
    so3_log,
    transform_wrench,
    wrench_transform,
)

IDENTITY_Q = np.array([1.0, 0.0, 0.0, 0.0])
Z = np.array([0.0, 0.0, 1.0])


# --------------------------------------------------------------------------
# Helpers (independent reference implementations)
# --------------------------------------------------------------------------
def assert_close(actual, desired, atol: float = 1e-15) -> None:
    """Absolute-tolerance comparison (rtol=0 so that a loose relative term cannot hide errors)."""
    np.testing.assert_allclose(actual, desired, rtol=0.0, atol=atol)


def rng(seed: int = 0) -> np.random.Generator:
    return np.random.default_rng(seed)


def random_unit(gen: np.random.Generator, n: int) -> np.ndarray:
    v = gen.normal(size=n)
    return v / np.linalg.norm(v)


def rotvec_samples(gen: np.random.Generator, count: int = 200) -> list[np.ndarray]:
    """Rotation vectors with angles in [0, pi], deliberately including near 0 and near pi."""
    special = [0.0, 1e-12, 1e-9, 1e-6, 1e-4, 9.99e-3, 1.001e-2, 0.1,
               math.pi - 1e-3, math.pi - 1e-6, math.pi - 1e-9, math.pi]
    angles = list(special)
    angles += list(gen.uniform(0.0, math.pi, size=count - len(special)))
    return [random_unit(gen, 3) * a for a in angles]


def expm(A: np.ndarray, terms: int = 60) -> np.ndarray:
    """Matrix exponential by scaling-and-squaring of the Taylor series (reference only)."""
    k = max(0, int(np.ceil(np.log2(max(np.linalg.norm(A, ord=np.inf), 1e-300)))) + 1)
    B = A / 2.0**k
    out = np.eye(A.shape[0])
    term = np.eye(A.shape[0])
    for i in range(1, terms):
        term = term @ B / i
        out = out + term
    for _ in range(k):
        out = out @ out
    return out


def twist_hat(twist: np.ndarray) -> np.ndarray:
    H = np.zeros((4, 4))
    H[:3, :3] = skew(twist[3:])
    H[:3, 3] = twist[:3]
    return H


def Rx(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=float)


def Ry(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=float)


def Rz(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=float)


def same_rotation_quat(q1: np.ndarray, q2: np.ndarray, atol: float) -> bool:
    return min(np.linalg.norm(q1 - q2), np.linalg.norm(q1 + q2)) < atol


def random_pose(gen: np.random.Generator) -> np.ndarray:
    return se3_from_pos_quat(gen.uniform(-2.0, 2.0, size=3), random_unit(gen, 4))


# --------------------------------------------------------------------------
# Quaternions and matrices
# --------------------------------------------------------------------------
def test_quat_normalize_and_zero():
    assert_close(quat_normalize([2.0, 0.0, 0.0, 0.0]), IDENTITY_Q)
    assert_close(np.linalg.norm(quat_normalize([1.0, 2.0, 3.0, 4.0])), 1.0)
    with pytest.raises(ValueError):
        quat_normalize([0.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError):
        quat_normalize([1.0, 0.0, 0.0])


def test_matrix_quat_round_trip_200_rotations():
    gen = rng(1)
    samples = rotvec_samples(gen, 200)
    assert len(samples) == 200
    for rotvec in samples:
        R = so3_exp(rotvec)
        # so3_exp must produce a proper rotation.
        assert_close(R @ R.T, np.eye(3), atol=1e-14)
        assert abs(np.linalg.det(R) - 1.0) < 1e-14

        q = quat_from_matrix(R)
        assert q[0] >= 0.0
        assert abs(np.linalg.norm(q) - 1.0) < 1e-15
        assert_close(matrix_from_quat(q), R, atol=1e-14)

        # Agreement with the axis-angle quaternion (up to the q/-q ambiguity).
        assert same_rotation_quat(q, quat_exp(rotvec), atol=1e-13)

        q_rand = random_unit(gen, 4)
        q_back = quat_from_matrix(matrix_from_quat(q_rand))
        assert same_rotation_quat(q_back, q_rand, atol=1e-14)


def test_quat_from_matrix_near_pi_accuracy():
    # Naive trace formulas lose ~all digits of the axis here; Shepperd must not.
    axis = np.array([0.3, -0.5, 0.81])
    axis /= np.linalg.norm(axis)
    for eps in (0.0, 1e-12, 1e-8, 1e-5):
        angle = math.pi - eps
        q = quat_from_matrix(so3_exp(axis * angle))
        expected = np.concatenate(([math.cos(angle / 2)], math.sin(angle / 2) * axis))
        assert same_rotation_quat(q, expected, atol=1e-14)


def test_quat_multiply_matches_matrix_product():
    gen = rng(2)
    for _ in range(50):
        a, b = random_unit(gen, 4), random_unit(gen, 4)
        assert_close(
            matrix_from_quat(quat_multiply(a, b)),
            matrix_from_quat(a) @ matrix_from_quat(b),
            atol=1e-14,
        )
    # Hamilton sign convention: i * j = k.
    assert_close(quat_multiply([0, 1, 0, 0], [0, 0, 1, 0]), [0, 0, 0, 1])


def test_quat_conjugate_is_inverse():
    gen = rng(3)
    q = random_unit(gen, 4)
    assert_close(quat_multiply(q, quat_conjugate(q)), IDENTITY_Q, atol=1e-15)
    assert_close(matrix_from_quat(quat_conjugate(q)), matrix_from_quat(q).T, atol=1e-15)


def test_quat_from_axis_angle():
    assert_close(matrix_from_quat(quat_from_axis_angle([0, 0, 2.0], 0.7)), Rz(0.7), atol=1e-15)
    assert_close(matrix_from_quat(quat_from_axis_angle([1, 0, 0], -1.2)), Rx(-1.2), atol=1e-15)
    with pytest.raises(ValueError):
        quat_from_axis_angle([0, 0, 0], 1.0)


def test_quat_from_rpy_matches_fixed_axis_xyz():
    gen = rng(4)
    for _ in range(30):
        roll, pitch, yaw = gen.uniform(-math.pi, math.pi, size=3)
        R_expected = Rz(yaw) @ Ry(pitch) @ Rx(roll)
        assert_close(matrix_from_quat(quat_from_rpy(roll, pitch, yaw)), R_expected, atol=1e-14)


def test_rpy_round_trip():
    gen = rng(5)
    for _ in range(100):
        roll = gen.uniform(-math.pi + 1e-6, math.pi - 1e-6)
        pitch = gen.uniform(-math.pi / 2 + 1e-3, math.pi / 2 - 1e-3)
        yaw = gen.uniform(-math.pi + 1e-6, math.pi - 1e-6)
        assert_close(rpy_from_quat(quat_from_rpy(roll, pitch, yaw)), [roll, pitch, yaw], atol=1e-11)


@pytest.mark.parametrize("pitch", [math.pi / 2, -math.pi / 2])
def test_rpy_gimbal_lock_reproduces_rotation(pitch):
    q = quat_from_rpy(0.4, pitch, -1.1)
    rpy = rpy_from_quat(q)
    assert rpy[0] == 0.0
    assert abs(rpy[1] - pitch) < 1e-7
    assert_close(matrix_from_quat(quat_from_rpy(*rpy)), matrix_from_quat(q), atol=1e-12)


# --------------------------------------------------------------------------
# Exponential / logarithm maps
# --------------------------------------------------------------------------
def test_skew_is_cross_product():
    gen = rng(6)
    a, b = gen.normal(size=3), gen.normal(size=3)
    assert_close(skew(a) @ b, np.cross(a, b), atol=1e-15)
    assert_close(skew(a), -skew(a).T)


def test_so3_exp_matches_matrix_exponential_and_quat_exp():
    gen = rng(7)
    for rotvec in rotvec_samples(gen, 60):
        R = so3_exp(rotvec)
        assert_close(R, expm(skew(rotvec)), atol=1e-13)
        assert_close(matrix_from_quat(quat_exp(rotvec)), R, atol=1e-14)


def test_so3_small_angle_branch_is_continuous():
    axis = np.array([0.6, 0.0, 0.8])
    for angle in (1e-2 * (1 - 1e-9), 1e-2 * (1 + 1e-9)):
        # Both sides of the Taylor switch must agree with the reference to machine precision.
        assert_close(so3_exp(axis * angle), expm(skew(axis * angle)), atol=4e-16)
        assert_close(so3_log(so3_exp(axis * angle)), axis * angle, atol=1e-16)
        assert_close(quat_log(quat_exp(axis * angle)), axis * angle, atol=1e-17)


def test_so3_exp_log_round_trip():
    gen = rng(8)
    for rotvec in rotvec_samples(gen, 200):
        angle = np.linalg.norm(rotvec)
        R = so3_exp(rotvec)
        w = so3_log(R)
        assert np.linalg.norm(w) <= math.pi + 1e-15
        assert_close(so3_exp(w), R, atol=1e-14)
        if angle < math.pi - 1e-7:
            # Unique logarithm away from pi.
            assert_close(w, rotvec, atol=1e-12)
        else:
            # At (or numerically at) pi the axis sign is arbitrary.
            assert min(np.linalg.norm(w - rotvec), np.linalg.norm(w + rotvec)) < 1e-7


def test_quat_log_shortest_path_and_round_trip():
    gen = rng(9)
    for rotvec in rotvec_samples(gen, 50):
        if np.linalg.norm(rotvec) >= math.pi:
            continue  # exactly pi: the axis sign is ambiguous
        q = quat_exp(rotvec)
        assert_close(quat_log(q), rotvec, atol=1e-12)
        assert_close(quat_log(-q), rotvec, atol=1e-12)
    # A 270 deg rotation about z is the -90 deg rotation about z.
    q = quat_from_axis_angle(Z, 1.5 * math.pi)
    assert_close(quat_log(q), [0.0, 0.0, -0.5 * math.pi], atol=1e-14)


def test_se3_exp_matches_matrix_exponential():
    gen = rng(10)
    for rotvec in rotvec_samples(gen, 40):
        twist = np.concatenate((gen.uniform(-1.0, 1.0, size=3), rotvec))
        assert_close(se3_exp(twist), expm(twist_hat(twist)), atol=1e-13)
    # Pure translation.
    assert_close(se3_exp([0.1, -0.2, 0.3, 0, 0, 0])[:3, 3], [0.1, -0.2, 0.3])


def test_se3_small_angle_branches_are_accurate():
    # Just below / above the Taylor-series switch and deep inside it: compare
    # with the reference matrix exponential and invert again.
    gen = rng(19)
    for angle in (1e-8, 1e-5, 1e-3, 5e-3, 9.99e-3, 1.001e-2, 2e-2):
        for _ in range(5):
            twist = np.concatenate((gen.uniform(-2.0, 2.0, size=3), random_unit(gen, 3) * angle))
            T = se3_exp(twist)
            assert_close(T, expm(twist_hat(twist)), atol=2e-15)
            assert_close(se3_log(T), twist, atol=2e-15)


def test_se3_exp_log_round_trip():
    gen = rng(11)
    for rotvec in rotvec_samples(gen, 200):
        twist = np.concatenate((gen.uniform(-1.0, 1.0, size=3), rotvec))
        T = se3_exp(twist)
        xi = se3_log(T)
        assert_close(se3_exp(xi), T, atol=1e-13)
        if np.linalg.norm(rotvec) < math.pi - 1e-7:
            assert_close(xi, twist, atol=1e-11)
    # And starting from a random pose.
    for _ in range(50):
        T = random_pose(gen)
        assert_close(se3_exp(se3_log(T)), T, atol=1e-13)


# --------------------------------------------------------------------------
# Orientation error and slerp
# --------------------------------------------------------------------------
def test_orientation_error_about_z():
    q_measured = quat_from_axis_angle(Z, 0.3)
    err = orientation_error(q_measured, IDENTITY_Q)
    assert_close(err, [0.0, 0.0, 0.3], atol=1e-12)
    # The error is expressed in the base frame: a base-frame z-rotation
    # applied to any desired orientation gives the same error.
    q_desired = quat_from_rpy(0.2, -0.5, 1.0)
    q_measured = quat_multiply(quat_from_axis_angle(Z, 0.3), q_desired)
    assert_close(orientation_error(q_measured, q_desired), [0.0, 0.0, 0.3], atol=1e-12)
    # Swapping roles flips the sign.
    assert_close(orientation_error(q_desired, q_measured), [0.0, 0.0, -0.3], atol=1e-12)


def test_orientation_error_sign_invariance_and_definition():
    gen = rng(12)
    for _ in range(100):
        q_m, q_d = random_unit(gen, 4), random_unit(gen, 4)
        e = orientation_error(q_m, q_d)
        assert np.linalg.norm(e) <= math.pi + 1e-12
        for qm_s, qd_s in ((-q_m, q_d), (q_m, -q_d), (-q_m, -q_d)):
            assert_close(orientation_error(qm_s, qd_s), e, atol=1e-14)
        # exp(e) applied in the base frame to q_desired reproduces q_measured.
        assert same_rotation_quat(quat_multiply(quat_exp(e), q_d), q_m, atol=1e-13)
    assert_close(orientation_error(q_m, q_m), np.zeros(3), atol=1e-15)


def test_slerp_endpoints_and_midpoint():
    gen = rng(13)
    for _ in range(50):
        q0, q1 = random_unit(gen, 4), random_unit(gen, 4)
        assert same_rotation_quat(slerp(q0, q1, 0.0), q0, atol=1e-14)
        assert same_rotation_quat(slerp(q0, q1, 1.0), q1, atol=1e-13)
        total = np.linalg.norm(orientation_error(q1, q0))
        mid = slerp(q0, q1, 0.5)
        assert abs(np.linalg.norm(orientation_error(mid, q0)) - 0.5 * total) < 1e-12
        assert abs(np.linalg.norm(orientation_error(q1, mid)) - 0.5 * total) < 1e-12
        # Shortest path: the sign of q1 does not matter.
        assert same_rotation_quat(slerp(q0, -q1, 0.3), slerp(q0, q1, 0.3), atol=1e-14)
    # Known case: halfway between identity and 0.8 rad about z is 0.4 rad about z.
    assert_close(slerp(IDENTITY_Q, quat_from_axis_angle(Z, 0.8), 0.5),
                               quat_from_axis_angle(Z, 0.4), atol=1e-15)


def test_slerp_stable_for_nearly_equal_quaternions():
    q0 = quat_from_rpy(0.1, 0.2, 0.3)
    q1 = quat_multiply(quat_exp([1e-13, 0.0, 0.0]), q0)
    for s in (0.0, 0.25, 0.5, 1.0):
        q = slerp(q0, q1, s)
        assert np.all(np.isfinite(q))
        assert abs(np.linalg.norm(q) - 1.0) < 1e-15
        assert_close(q, q0, atol=1e-12)
    assert_close(slerp(q0, q0, 0.7), q0, atol=1e-15)
    with pytest.raises(ValueError):
        slerp(q0, q1, 1.5)


# --------------------------------------------------------------------------
# SE(3), adjoint and wrenches
# --------------------------------------------------------------------------
def test_se3_pos_quat_and_inverse():
    gen = rng(14)
    for _ in range(20):
        p, q = gen.normal(size=3), random_unit(gen, 4)
        T = se3_from_pos_quat(p, q)
        p2, q2 = pos_quat_from_se3(T)
        assert_close(p2, p)
        assert same_rotation_quat(q2, q, atol=1e-14)
        assert_close(T @ se3_inverse(T), np.eye(4), atol=1e-14)
        assert_close(se3_inverse(T), np.linalg.inv(T), atol=1e-13)
    # Direction convention: p_a = T_a_b @ p_b.
    T_a_b = se3_from_pos_quat([1.0, 0.0, 0.0], quat_from_axis_angle(Z, math.pi / 2))
    assert_close(T_a_b @ [1.0, 0.0, 0.0, 1.0], [1.0, 1.0, 0.0, 1.0], atol=1e-15)


def test_adjoint_matches_finite_difference_point_velocity():
    gen = rng(15)
    h = 1e-6
    for _ in range(20):
        T_a_b = random_pose(gen)
        twist_b = gen.normal(size=6)
        twist_a = adjoint(T_a_b) @ twist_b
        v_a, w_a = twist_a[:3], twist_a[3:]
        # A body moving with constant twist twist_b (expressed in b) carries a
        # point x_b(t) = exp(t twist_b) x_b(0); observe it from frame a.
        x_b0 = np.append(gen.normal(size=3), 1.0)

        def x_a(t, T_a_b=T_a_b, twist_b=twist_b, x_b0=x_b0):
            return (T_a_b @ se3_exp(t * twist_b) @ x_b0)[:3]

        vel_fd = (x_a(h) - x_a(-h)) / (2.0 * h)
        vel_twist = v_a + np.cross(w_a, x_a(0.0))
        assert_close(vel_fd, vel_twist, atol=1e-8)


def test_adjoint_group_properties():
    gen = rng(16)
    T1, T2 = random_pose(gen), random_pose(gen)
    assert_close(adjoint(T1 @ T2), adjoint(T1) @ adjoint(T2), atol=1e-13)
    assert_close(adjoint(se3_inverse(T1)), np.linalg.inv(adjoint(T1)), atol=1e-12)


def test_wrench_transform_is_dual_of_adjoint_and_preserves_power():
    gen = rng(17)
    for _ in range(50):
        T_a_b = random_pose(gen)
        assert_close(wrench_transform(T_a_b), adjoint(se3_inverse(T_a_b)).T, atol=1e-14)
        twist_b, wrench_b = gen.normal(size=6), gen.normal(size=6)
        twist_a = adjoint(T_a_b) @ twist_b
        wrench_a = transform_wrench(T_a_b, wrench_b)
        assert abs(twist_a @ wrench_a - twist_b @ wrench_b) < 1e-12


def test_pure_force_at_offset_gives_r_cross_f():
    gen = rng(18)
    r = np.array([0.2, -0.1, 0.5])  # point of application in frame a [m]
    f_a = np.array([1.0, 2.0, -3.0])  # force [N], in frame a
    # Frame b sits at r; check with identity and with a random orientation.
    for q in (IDENTITY_Q, random_unit(gen, 4)):
        T_a_b = se3_from_pos_quat(r, q)
        f_b = T_a_b[:3, :3].T @ f_a
        wrench_a = transform_wrench(T_a_b, np.concatenate((f_b, np.zeros(3))))
        assert_close(wrench_a[:3], f_a, atol=1e-14)
        assert_close(wrench_a[3:], np.cross(r, f_a), atol=1e-14)


# --------------------------------------------------------------------------
# Input handling
# --------------------------------------------------------------------------
def test_accepts_lists_and_does_not_mutate_inputs():
    q = [0.9, 0.1, -0.3, 0.2]
    q_arr = np.array(q)
    R = matrix_from_quat(q).tolist()
    T = se3_from_pos_quat([0.1, 0.2, 0.3], q).tolist()
    twist = [0.1, -0.2, 0.3, 0.4, -0.5, 0.6]
    assert isinstance(matrix_from_quat(q), np.ndarray)

    calls = [
        lambda: quat_normalize(q_arr),
        lambda: quat_multiply(q, q_arr),
        lambda: quat_conjugate(q_arr),
        lambda: quat_from_matrix(R),
        lambda: quat_from_axis_angle([0, 0, 1], 0.5),
        lambda: rpy_from_quat(q),
        lambda: so3_exp([0.1, 0.2, 0.3]),
        lambda: so3_log(R),
        lambda: quat_exp([0.1, 0.2, 0.3]),
        lambda: quat_log(q_arr),
        lambda: orientation_error(q, q_arr),
        lambda: slerp(q, q_arr, 0.5),
        lambda: pos_quat_from_se3(T),
        lambda: se3_inverse(T),
        lambda: se3_exp(twist),
        lambda: se3_log(T),
        lambda: skew([1, 2, 3]),
        lambda: adjoint(T),
        lambda: wrench_transform(T),
        lambda: transform_wrench(T, twist),
    ]
    for call in calls:
        call()
    np.testing.assert_array_equal(q_arr, q)

    # Array inputs must come back untouched, and outputs must not alias them.
    T_arr = np.array(T)
    T_copy = T_arr.copy()
    p, _ = pos_quat_from_se3(T_arr)
    p[:] = 0.0
    se3_inverse(T_arr)
    se3_log(T_arr)
    adjoint(T_arr)
    np.testing.assert_array_equal(T_arr, T_copy)
    q_unit = quat_normalize(q_arr)
    q_unit[0] = 0.0
    np.testing.assert_array_equal(q_arr, q)


def test_rejects_wrong_shapes():
    with pytest.raises(ValueError):
        so3_exp([1.0, 2.0])
    with pytest.raises(ValueError):
        se3_log(np.eye(3))
    with pytest.raises(ValueError):
        transform_wrench(np.eye(4), [1.0, 2.0, 3.0])


def test_rotation_angle_between_is_the_norm_of_the_orientation_error():
    from common.geometry import orientation_error, rotation_angle_between

    rng = np.random.default_rng(11)
    for _ in range(200):
        a, b = rng.normal(size=4), rng.normal(size=4)
        scale = rng.uniform(0.1, 10.0)  # unnormalised inputs give the same angle
        expected = float(np.linalg.norm(orientation_error(a, b)))
        assert rotation_angle_between(scale * a, b) == pytest.approx(expected, abs=1e-12)
    q = np.array([1.0, 0.0, 0.0, 0.0])
    assert rotation_angle_between(q, q) == 0.0
    assert rotation_angle_between([0.0, 0.0, 0.0, 1.0], q) == pytest.approx(np.pi)  # half a turn
    assert rotation_angle_between(-q, q) == 0.0  # q and -q are one orientation


def test_compiled_quat_from_rotation_equals_quat_from_matrix_on_every_branch():
    """Random rotations, and rotations by nearly pi about each axis (the other three branches of Shepperd's method),
    read from 3 x 3 and from 4 x 4 homogeneous matrices."""
    from common.geometry import matrix_from_quat, quat_from_matrix
    from common.rotation_kernel import quat_from_rotation

    rng = np.random.default_rng(11)
    rotations = [matrix_from_quat(rng.normal(size=4)) for _ in range(500)]
    for axis in np.eye(3):
        for angle in (np.pi, np.pi - 1e-3, np.pi - 0.5):
            rotations.append(matrix_from_quat(np.r_[np.cos(angle / 2), np.sin(angle / 2) * axis]))
    out = np.empty(4)
    branches = set()
    for R in rotations:
        H = np.eye(4)
        H[:3, :3] = R
        expected = quat_from_matrix(R)
        for matrix in (R, H):
            quat_from_rotation(matrix, out)
            assert np.max(np.abs(out - expected)) <= 1e-15, (R, out, expected)  # a few ulp: the norms differ
        branches.add(int(np.argmax([np.trace(R), *np.diag(R)])))
    assert branches == {0, 1, 2, 3}
