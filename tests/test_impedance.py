"""Cartesian impedance: the law against a NumPy/SciPy reference, limits, safe hold, closed loop."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from scipy.spatial.transform import Rotation

from cmpjax.control import impedance as imp
from cmpjax.sim import robots, rollout as ro
from cmpjax.sim.backends import make_backend
from cmpjax.sim.tasks.base import FreeSpaceTask
from cmpjax.control.robot_state import RobotState

torque = jax.jit(imp.impedance_torque)   # one compile per signature instead of op-by-op dispatch


def _random_state(rng, n=7):
    J = rng.normal(size=(6, n))
    A = rng.normal(size=(n, n))
    M = A @ A.T + n * np.eye(n)
    quat = Rotation.random(random_state=1).as_quat()[[3, 0, 1, 2]]
    return RobotState(q=rng.normal(size=n), qd=rng.normal(size=n), tcp_pos=rng.normal(size=3), tcp_quat=quat,
                      tcp_vel=J @ rng.normal(size=n), jac=J, mass=M, bias=rng.normal(size=n),
                      tau_ext=np.zeros(n))


def _spd(rng, scale):
    A = rng.normal(size=(3, 3))
    return scale * (A @ A.T + 0.5 * np.eye(3))


def _reference_torque(p, st, ref):
    """Plain NumPy/SciPy implementation of the documented law (no rate limit)."""
    n = st.jac.shape[1]
    J, M = np.asarray(st.jac), np.asarray(st.mass)
    lam = float(p.jac_damping)
    Lam = np.linalg.inv(J @ np.linalg.solve(M, J.T) + lam ** 2 * np.eye(6))
    R = Rotation.from_quat(np.asarray(ref.quat)[[1, 2, 3, 0]]) * Rotation.from_quat(np.asarray(st.tcp_quat)[[1, 2, 3, 0]]).inv()
    e = np.concatenate([np.asarray(ref.pos) - st.tcp_pos, R.as_rotvec()])
    D = np.zeros((6, 6))
    for s, K in ((slice(0, 3), np.asarray(ref.K_pos)), (slice(3, 6), np.asarray(ref.K_rot))):
        k, Q = scipy.linalg.eigh(K, Lam[s, s])     # K Q = Lam Q diag(k), Q^T Lam Q = I
        Qinv = Q.T @ Lam[s, s]
        D[s, s] = 2 * float(p.damping_ratio) * Qinv.T @ np.diag(np.sqrt(np.maximum(k, 0))) @ Qinv
    K6 = scipy.linalg.block_diag(ref.K_pos, ref.K_rot)
    F = K6 @ e + D @ (np.asarray(ref.vel) - J @ st.qd) + np.asarray(ref.wrench_ff)
    N = np.eye(n) - J.T @ np.linalg.solve(J @ J.T + lam ** 2 * np.eye(6), J)
    tau = J.T @ F + N @ (float(p.null_stiffness) * (np.asarray(p.q_null) - st.q) - float(p.null_damping) * st.qd) + st.bias
    return np.clip(tau, -np.asarray(p.tau_max), np.asarray(p.tau_max))


def test_torque_law_matches_numpy_reference(x64, rng):
    st = _random_state(rng)
    p = imp.impedance_params(robots.fr3_info(), damping_ratio=0.8, null_stiffness=5.0, tau_max=[1e6] * 7)
    p = jax.tree_util.tree_map(lambda x: jnp.asarray(x, jnp.float64), p)
    quat = Rotation.from_rotvec([0.3, -0.2, 0.5]).as_quat()[[3, 0, 1, 2]]
    ref = imp.impedance_ref(rng.normal(size=3), quat, _spd(rng, 500.0), _spd(rng, 20.0),
                            vel=rng.normal(size=6), wrench_ff=rng.normal(size=6))
    tau = imp.impedance_torque(p, st, ref)
    np.testing.assert_allclose(np.asarray(tau), _reference_torque(p, st, ref), rtol=1e-7, atol=1e-7)


def test_damping_is_critical_on_decoupled_axes(x64):
    m, k = 2.5, np.array([100.0, 400.0, 900.0])
    D = imp.cartesian_damping(jnp.diag(k), jnp.diag(k / 10), m * jnp.eye(6), 1.0)
    np.testing.assert_allclose(np.diag(D[:3, :3]), 2 * np.sqrt(k * m), rtol=1e-5)
    np.testing.assert_allclose(np.diag(D[3:, 3:]), 2 * np.sqrt(k / 10 * m), rtol=1e-5)
    np.testing.assert_allclose(D - np.diag(np.diag(D)), 0.0, atol=1e-6)


def test_torque_and_rate_limits_and_safe_hold(rng):
    st = _random_state(rng)
    p = imp.impedance_params(robots.fr3_info(), dtau_max=1000.0, control_dt=0.002)
    far = imp.impedance_ref(st.tcp_pos + 10.0, st.tcp_quat, 1e4 * np.eye(3), 1e3 * np.eye(3))
    tau = torque(p, st, far)
    assert np.all(np.abs(tau) <= np.asarray(p.tau_max) + 1e-4)
    assert np.isclose(np.max(np.abs(tau) / np.asarray(p.tau_max)), 1.0)
    tau_prev = jnp.zeros(7)
    tau_r = torque(p, st, far, tau_prev)
    assert np.all(np.abs(tau_r - tau_prev) <= 1000.0 * 0.002 + 1e-5)
    # Non-finite reference -> safe hold bias - hold_damping qd; non-finite state -> zero; never NaN.
    bad = far.replace(pos=jnp.array([np.nan, 0.0, 0.0]))
    hold = np.clip(st.bias - float(p.hold_damping) * st.qd, -np.asarray(p.tau_max), np.asarray(p.tau_max))
    np.testing.assert_allclose(torque(p, st, bad), hold, rtol=1e-5, atol=1e-5)
    bad_st = st.replace(jac=np.full((6, 7), np.inf))
    np.testing.assert_array_equal(torque(p, bad_st, far), 0.0)
    g = jax.grad(lambda x: torque(p, st, far.replace(pos=x)).sum())(jnp.asarray(st.tcp_pos))
    assert np.all(np.isfinite(g))
    with pytest.raises(ValueError, match="K_pos"):
        imp.impedance_ref(np.zeros(3), np.array([1.0, 0, 0, 0]), np.eye(2), 1.0)


def test_vmap_and_no_retrace(rng):
    st = _random_state(rng)
    p = imp.impedance_params(robots.fr3_info())
    ref = imp.impedance_ref(st.tcp_pos, st.tcp_quat, 300.0, 10.0)
    batch = jax.tree_util.tree_map(lambda x: jnp.stack([jnp.asarray(x, jnp.float32)] * 3), (st, ref))

    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(b):
        return jax.vmap(lambda s, r: imp.impedance_torque(p, s, r))(*b)

    out = f(batch)
    f(jax.tree_util.tree_map(lambda x: x + 0.01, batch))
    np.testing.assert_allclose(out[1], imp.impedance_torque(p, *jax.tree_util.tree_map(lambda x: x[1], batch)),
                               rtol=1e-5, atol=1e-4)


def _run_static(task, B, target_fn, K_pos, K_rot, duration, extra=None):
    be = make_backend("mujoco", task, n_threads=1)
    phys = task.sample_physics(jax.random.PRNGKey(0), B)
    if extra is not None:
        phys = phys.replace(extra=extra)
    obs0 = be.observe(be.reset(phys))
    target_pos, target_quat = target_fn(obs0)

    def policy(ps, obs, key):
        return ps, ()

    def executor(es, plan, obs, wrench, t, key):
        i = es
        return es, imp.impedance_ref(target_pos[i], target_quat[i], K_pos[i], K_rot[i])

    res = ro.rollout(be, task, phys, policy, executor, key=jax.random.PRNGKey(1),
                     impedance_params=imp.impedance_params(task.robot_info), executor_state0=jnp.arange(B),
                     states_batched=True, duration_s=duration, log_every=25)
    return res, target_pos, target_quat


def test_closed_loop_converges_to_static_target_tool_and_fr3():
    from cmpjax.geometry import quaternion
    for robot, dur, tol_p, tol_r in (("tool", 1.0, 5e-4, 5e-3), ("fr3", 1.6, 2e-3, 2e-2)):
        task = FreeSpaceTask(robot, floor=False)
        B = 2
        off = jnp.array([[0.05, -0.03, 0.04], [-0.04, 0.05, -0.03]])
        rot = quaternion.exp(jnp.array([[0.2, -0.1, 0.15], [-0.1, 0.2, 0.0]]))

        def target(obs0):
            return obs0.robot.tcp_pos + off, quaternion.multiply(rot, obs0.robot.tcp_quat)

        K_pos = jnp.stack([600.0 * jnp.eye(3)] * B)
        K_rot = jnp.stack([30.0 * jnp.eye(3)] * B)
        res, tp, tq = _run_static(task, B, target, K_pos, K_rot, dur)
        assert not res.failed.any()
        err_p = np.linalg.norm(res.final_obs.robot.tcp_pos - tp, axis=-1)
        err_r = np.asarray(quaternion.distance(res.final_obs.robot.tcp_quat, tq))
        assert np.all(err_p < tol_p), (robot, err_p)
        assert np.all(err_r < tol_r), (robot, err_r)
        # It moved: the start was 5-7 cm away.
        assert np.all(np.linalg.norm(res.log.tcp_pos[:, 0] - tp, axis=-1) > 0.04)


def test_stiffness_eigendirections_honoured_under_known_force():
    """Tool pushed at its TCP by a constant 4 N force (slide-joint torques) settles at K^-1 F."""
    task = FreeSpaceTask("tool", floor=False, tracked_joints=robots.TOOL_JOINTS[:3])
    R = Rotation.from_rotvec([0.4, -0.7, 0.3]).as_matrix()
    k = np.array([300.0, 1000.0, 3000.0])
    K = R @ np.diag(k) @ R.T
    forces = np.concatenate([4.0 * R.T, [[2.0, -3.0, 1.0]]])     # rows: eigenvectors, then a generic F
    B = forces.shape[0]
    res, tp, _ = _run_static(task, B, lambda o: (o.robot.tcp_pos, o.robot.tcp_quat),
                             jnp.asarray(np.stack([K] * B), jnp.float32), jnp.stack([20.0 * jnp.eye(3)] * B), 1.2,
                             extra={"joint_torque": jnp.asarray(forces, jnp.float32)})
    disp = np.asarray(res.final_obs.robot.tcp_pos - tp)
    expect = np.linalg.solve(K, forces.T).T
    np.testing.assert_allclose(disp, expect, rtol=0.01, atol=2e-5)
    for i in range(3):   # along eigenvector i the displacement is F / k_i, parallel to it
        np.testing.assert_allclose(np.linalg.norm(disp[i]), 4.0 / k[i], rtol=0.01)
    # The wrench sensor sees the applied force (environment on robot), torque ~ 0.
    np.testing.assert_allclose(res.log.wrench[:, -1, :3], forces, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(res.log.wrench[:, -1, 3:], 0.0, atol=1e-3)


def test_tool_survives_an_orientation_target_beyond_its_euler_singularity():
    """A 100 deg target about the middle hinge's axis: the hinge stops at its limit (no gimbal lock)."""
    from cmpjax.geometry import quaternion
    task = FreeSpaceTask("tool", floor=False)
    lim = robots.TOOL_HINGE_LIMIT
    turn = quaternion.exp(jnp.array([[0.0, np.radians(100.0), 0.0]]))
    res, _, _ = _run_static(task, 1, lambda o: (o.robot.tcp_pos, quaternion.multiply(turn, o.robot.tcp_quat)),
                            jnp.full((1,), 1000.0)[:, None, None] * jnp.eye(3),
                            jnp.full((1,), 30.0)[:, None, None] * jnp.eye(3), 1.0)
    assert not bool(np.asarray(res.failed)[0])
    q = np.asarray(res.final_obs.robot.q)[0]
    assert np.all(np.isfinite(q)) and np.abs(q[3:]).max() <= lim + 0.06   # soft limit: a few 0.01 rad
    assert np.abs(q[3:]).max() > lim - 0.1                                # it went there
