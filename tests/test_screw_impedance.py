"""Tests for cmpjax.control.screw_impedance (DQ-CMP eqs. 18-19)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cmpjax.control import screw_impedance as si


def _dq(p, R):
    """r + eps 1/2 t r (DQ-CMP eq. 2) in NumPy from a position (3,) and a scipy rotation."""
    r = R.as_quat()[[3, 0, 1, 2]]
    t = np.array([0.0, *p])
    w1, x1, y1, z1 = t
    w2, x2, y2, z2 = r
    tr = np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                   w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])
    return np.concatenate([r, 0.5 * tr])


def test_pure_translation_and_rotation_errors(x64):
    R = Rotation.from_rotvec([0.3, -0.5, 0.8])
    p = np.array([0.4, -0.1, 0.3])
    dp = np.array([0.05, 0.02, -0.03])
    e = np.asarray(si.pose_error_world(_dq(p, R), _dq(p + dp, R)))
    np.testing.assert_allclose(e, np.r_[dp, 0, 0, 0], atol=1e-12)      # world-frame translation, no rotation
    dR = Rotation.from_rotvec([0.2, 0.1, -0.3])
    # rotation about the TCP origin: world rotation vector of R_d R^T; the moment part vanishes
    e = np.asarray(si.pose_error_world(_dq(p, R), _dq(p, dR * R)))
    np.testing.assert_allclose(e, np.r_[0, 0, 0, dR.as_rotvec()], atol=1e-12)


def test_torque_terms(x64):
    rng = np.random.default_rng(0)
    J = rng.normal(size=(6, 7))
    qd = rng.normal(size=7)
    f_ff = rng.normal(size=6)
    x = _dq(np.array([0.3, 0.0, 0.5]), Rotation.from_rotvec([0.1, 0.2, 0.3]))
    p = si.make_params(k_w=100.0)
    np.testing.assert_allclose(p.D_w, 20.0)
    # at the desired pose only damping and feed-forward act: tau = J^T (-D J qd + f_ff)
    tau = si.torque(p, x, x, J, qd, f_ff=f_ff)
    np.testing.assert_allclose(tau, J.T @ (-20.0 * (J @ qd) + f_ff), atol=1e-10)
    x_d = _dq(np.array([0.35, 0.0, 0.5]), Rotation.from_rotvec([0.1, 0.2, 0.3]))
    tau = si.torque(p, x, x_d, J, np.zeros(7), bias=np.ones(7))
    np.testing.assert_allclose(tau, J.T @ np.r_[5.0, 0, 0, 0, 0, 0] + 1.0, atol=1e-10)
    K = np.diag([1.0, 2, 3, 4, 5, 6]); D = np.eye(6)
    pf = si.make_params(k_w=K, d_w=D, tau_max=0.5)
    tau = si.torque(pf, x, x_d, J, qd)
    np.testing.assert_allclose(tau, np.clip(J.T @ (K @ np.r_[0.05, 0, 0, 0, 0, 0] - J @ qd), -0.5, 0.5), atol=1e-10)


def test_closed_loop_converges_to_desired_pose(x64):
    """A floating unit-inertia tool (J = I) under eq. 18 reaches a far, rotated goal (checks sign and frames)."""
    p = si.make_params(k_w=25.0)
    x_d = _dq(np.array([0.5, -0.3, 0.2]), Rotation.from_rotvec([0.0, 2.0, 0.5]))   # ~120 deg away
    pos, R, v = np.zeros(3), Rotation.identity(), np.zeros(6)
    tau_fn = jax.jit(lambda x, v: si.torque(p, x, x_d, jnp.eye(6), v))
    dt = 0.005
    for _ in range(1500):
        a = np.asarray(tau_fn(_dq(pos, R), v))               # unit mass and inertia: twist rate = wrench
        v = v + dt * a
        pos = pos + dt * v[:3]
        R = Rotation.from_rotvec(dt * v[3:]) * R
    np.testing.assert_allclose(pos, [0.5, -0.3, 0.2], atol=1e-3)
    assert (Rotation.from_rotvec([0.0, 2.0, 0.5]) * R.inv()).magnitude() < 1e-3


def test_invalid_input_safe_hold_and_batching():
    p = si.make_params(k_w=50.0, hold_damping=2.0)
    x = jnp.asarray(_dq(np.zeros(3), Rotation.identity()), jnp.float32)
    qd = jnp.ones(6)
    bad = x.at[0].set(jnp.nan)
    tau = si.torque(p, bad, x, jnp.eye(6), qd)
    np.testing.assert_allclose(tau, -2.0 * np.ones(6))
    xs = jnp.stack([x, bad])
    taus = si.torque(p, xs, jnp.stack([x, x]), jnp.eye(6), jnp.zeros((2, 6)))
    assert taus.shape == (2, 6) and np.all(np.isfinite(np.asarray(taus)))
    with pytest.raises(ValueError, match="k_w"):
        si.make_params(k_w=np.ones(5))
    with pytest.raises(ValueError, match="qd"):
        si.torque(p, x, x, jnp.eye(6), jnp.zeros(5))


def test_screw_pose_error_in_the_cartesian_impedance(x64):
    """``impedance_torque(..., pose_error_fn=screw_pose_error)`` is eq. 18 with eq. 19's error: at
    rest with the identity task inertia it equals ``J^T K xi_w + bias`` built from scipy rotations."""
    from cmpjax.control import impedance
    from cmpjax.control.robot_state import RobotState
    rng = np.random.default_rng(1)
    R = Rotation.from_rotvec([0.2, -0.4, 0.1])
    dR = Rotation.from_rotvec([0.3, 0.1, -0.2])
    p, p_d = np.array([0.4, 0.0, 0.3]), np.array([0.45, -0.02, 0.33])
    quat = lambda r: r.as_quat()[[3, 0, 1, 2]]
    J = rng.normal(size=(6, 7))
    st = RobotState(q=jnp.zeros(7), qd=jnp.zeros(7), tcp_pos=jnp.asarray(p), tcp_quat=jnp.asarray(quat(R)),
                    tcp_vel=jnp.zeros(6), jac=jnp.asarray(J), mass=jnp.eye(7), bias=jnp.asarray(rng.normal(size=7)),
                    tau_ext=jnp.zeros(7))
    ref = impedance.impedance_ref(jnp.asarray(p_d), jnp.asarray(quat(dR * R)), 300.0, 20.0)
    xi = np.asarray(si.screw_pose_error(st, ref))
    np.testing.assert_allclose(xi, si.pose_error_world(_dq(p, R), _dq(p_d, dR * R)), atol=1e-12)
    np.testing.assert_allclose(xi[3:], dR.as_rotvec(), atol=1e-12)    # rotation part: the world rotation vector
    ip = impedance.impedance_params(type("Info", (), {"n": 7, "kind": "x", "tau_max": [1e9] * 7, "q_home": [0.0] * 7})(),
                                    null_stiffness=0.0, null_damping=0.0)
    tau = impedance.impedance_torque(ip, st, ref, pose_error_fn=si.screw_pose_error)
    K = np.diag([300.0] * 3 + [20.0] * 3)
    np.testing.assert_allclose(tau, J.T @ (K @ xi) + np.asarray(st.bias), rtol=1e-9, atol=1e-9)
    # The default (quaternion) error differs from eq. 19's translation part once the pose rotates.
    tau_q = impedance.impedance_torque(ip, st, ref)
    assert np.abs(np.asarray(tau_q) - np.asarray(tau)).max() > 1e-3
