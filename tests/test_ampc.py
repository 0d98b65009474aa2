import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from cmpjax.control import ampc
from cmpjax.geometry import quaternion
from cmpjax.sim import robots

TIP = 0.1


def _fr3_model():
    return ampc.rigid_chain_model(robots.FR3_DH, robots.FR3_INERTIALS, flange_d=robots.FR3_FLANGE_D,
                                  tcp_offset=(0.0, 0.0, TIP), payload=(0.2, (0.0, 0.0, 0.02), (1e-4, 1e-4, 1e-4, 0, 0, 0)),
                                  armature=robots.FR3_ARMATURE)


@pytest.fixture(scope="module")
def mj():
    spec, info = robots.robot_spec("fr3", tool="finger", tip_length=TIP)
    m = spec.compile()
    return m, mujoco.MjData(m)


def test_rigid_chain_matches_mujoco(x64, mj):
    m, d = mj
    model = _fr3_model()
    inertia, bias, fk = jax.jit(model.inertia), jax.jit(model.bias), jax.jit(model.fk)
    jac = jax.jit(model.jacobian)
    jac_ad = jax.jit(ampc.autodiff_jacobian(model.fk))
    rng = np.random.default_rng(0)
    for _ in range(3):
        q = rng.uniform(np.array(robots.FR3_Q_MIN) * 0.8, np.array(robots.FR3_Q_MAX) * 0.8)
        qd = rng.normal(size=7)
        d.qpos[:] = q
        d.qvel[:] = qd
        mujoco.mj_forward(m, d)
        M = np.zeros((7, 7))
        mujoco.mj_fullM(m, d, M)
        np.testing.assert_allclose(inertia(jnp.asarray(q)), M, atol=1e-9)
        np.testing.assert_allclose(bias(jnp.asarray(q), jnp.asarray(qd)), d.qfrc_bias, atol=1e-8)
        sid = m.site("tcp").id
        p, R = fk(jnp.asarray(q))
        np.testing.assert_allclose(p, d.site_xpos[sid], atol=1e-12)
        np.testing.assert_allclose(R, d.site_xmat[sid].reshape(3, 3), atol=1e-12)
        jacp, jacr = np.zeros((3, 7)), np.zeros((3, 7))
        mujoco.mj_jacSite(m, d, jacp, jacr, sid)
        np.testing.assert_allclose(jac(jnp.asarray(q)), np.vstack([jacp, jacr]), atol=1e-10)
        np.testing.assert_allclose(jac_ad(jnp.asarray(q)), np.vstack([jacp, jacr]), atol=1e-10)


def test_compliance_eqs_23_25_pointwise():
    c = ampc.ComplianceParams(k_lin_min=100, k_lin_max=900, k_ang_min=5, k_ang_max=50, alpha_k=-12, c_k=0.4,
                              f_r_min=-8, f_r_max=-1, alpha_r=-9, c_r=0.6, zeta=0.7)
    n = np.array([0.0, -0.6, 0.8])
    r = np.array([0.4, 0.1, 0.3])
    wst = np.arange(6.0)
    for S in (0.0, 0.3, 0.9):
        kl = 100 + 800 / (1 + np.exp(-12 * (0.4 - S)))
        ka = 5 + 45 / (1 + np.exp(-12 * (0.4 - S)))
        F = (-8 + 7 / (1 + np.exp(-9 * (0.6 - S)))) * n
        K, D, lam = ampc.contact_parameters(c, S, n, r, wst)
        np.testing.assert_allclose(K, np.r_[kl * np.abs(n), ka * np.abs(n)], rtol=1e-5)
        np.testing.assert_allclose(D, 2 * 0.7 * np.sqrt(np.r_[kl * np.abs(n), ka * np.abs(n)]), rtol=1e-5)
        np.testing.assert_allclose(lam, wst + np.r_[F, np.cross(r, F)], rtol=1e-5, atol=1e-6)
    # softer when uncertain (alpha < 0)
    assert float(ampc.adapted_stiffness(c, 0.9, n)[2]) < float(ampc.adapted_stiffness(c, 0.1, n)[2])


def test_contact_dynamics_match_eq17_18(x64, mj):
    m, d = mj
    model = _fr3_model()
    q = jnp.asarray(robots.FR3_Q_HOME)
    qd = jnp.linspace(-0.3, 0.3, 7)
    tau = jnp.linspace(1.0, -1.0, 7)
    p, R = model.fk(q)
    ref = ampc.StepReference(q_d=q, qd_d=qd, u_ref=tau, p_c=p + jnp.array([0.01, -0.02, 0.005]),
                             R_c=quaternion.to_matrix(quaternion.exp(jnp.array([0.02, 0.0, -0.01]))) @ R,
                             K=jnp.array([500.0, 500, 800, 20, 20, 20]), D=jnp.full(6, 10.0), lam_d=jnp.arange(6.0))
    # independent: MuJoCo mass matrix/bias/Jacobian and SciPy rotation vector
    from scipy.spatial.transform import Rotation
    d.qpos[:] = np.asarray(q)
    d.qvel[:] = np.asarray(qd)
    mujoco.mj_forward(m, d)
    M = np.zeros((7, 7))
    mujoco.mj_fullM(m, d, M)
    jacp, jacr = np.zeros((3, 7)), np.zeros((3, 7))
    mujoco.mj_jacSite(m, d, jacp, jacr, m.site("tcp").id)
    J = np.vstack([jacp, jacr])
    Rm = d.site_xmat[m.site("tcp").id].reshape(3, 3)
    e = np.r_[np.asarray(ref.p_c) - d.site_xpos[m.site("tcp").id],
              Rotation.from_matrix(np.asarray(ref.R_c) @ Rm.T).as_rotvec()]
    lam = np.asarray(ref.K) * e - np.asarray(ref.D) * (J @ np.asarray(qd)) + np.asarray(ref.lam_d)
    qdd = np.linalg.solve(M, np.asarray(tau) + J.T @ lam - d.qfrc_bias)
    fd = jax.jit(lambda q, qd, tau, ref: ampc.forward_dynamics(model, q, qd, tau, ref))
    np.testing.assert_allclose(fd(q, qd, tau, ref), qdd, rtol=1e-7, atol=1e-8)


def test_differential_ik_tracks_reachable_path():
    model = _fr3_model()
    q0 = jnp.asarray(robots.FR3_Q_HOME, jnp.float32)
    p0, R0 = jax.jit(model.fk)(q0)
    H = 20
    s = jnp.linspace(0, 1, H)[:, None]
    p_ref = p0 + s * jnp.array([0.05, -0.03, -0.04])
    R_ref = jnp.broadcast_to(R0, (H, 3, 3))
    q_d, qd_d = jax.jit(lambda q: ampc.differential_ik(model, q, p_ref, R_ref, 0.01, damping=1e-3))(q0)
    p, R = jax.jit(jax.vmap(model.fk))(q_d)
    np.testing.assert_allclose(p, p_ref, atol=5e-4)
    np.testing.assert_allclose(R, R_ref, atol=5e-3)
    np.testing.assert_allclose(qd_d[1:], np.diff(np.asarray(q_d), axis=0) / 0.01, rtol=1e-5, atol=1e-5)


def _params(model, H):
    n = model.n
    return ampc.Params(model=model, dt=0.005, w_q=jnp.full(n, 100.0), w_qd=jnp.full(n, 1.0), w_u=jnp.full(n, 1e-3),
                           q_min=jnp.asarray(robots.FR3_Q_MIN), q_max=jnp.asarray(robots.FR3_Q_MAX),
                           qd_max=jnp.asarray(robots.FR3_QD_MAX), tau_max=jnp.asarray(robots.FR3_TAU_MAX))


def test_ampc_receding_horizon_tracks_and_respects_limits():
    """60 MPC ticks (0.3 s) towards a TCP goal 2 cm below the start, on a plant that is the
    prediction model, for two worlds in one vmapped tick: the CIM off (world 0) and on (world 1;
    the eq. 18 wrench then acts in the plant as predicted). Torques stay within the limits, each
    solve's cost never rises, and the TCP closes most of the distance. (A plant without the CIM
    under a CIM prediction does not track: the MPC leaves the predicted CIM pull to do the work.)"""
    model = _fr3_model()
    H = 10
    params = _params(model, H)
    comp = ampc.ComplianceParams()
    q0 = jnp.asarray(robots.FR3_Q_HOME, jnp.float32)
    p0, R0 = model.fk(q0)
    goal = p0 + jnp.array([0.0, 0.0, -0.02])
    p_ref = jnp.broadcast_to(goal, (H, 3))
    R_ref = jnp.broadcast_to(R0, (H, 3, 3))
    w = jnp.zeros((H, 6))
    cim = jnp.array([0.0, 1.0])

    @jax.jit
    @jax.vmap
    def tick(state, q, qd, on):
        ref = ampc.make_reference(params, comp, q, p_ref, R_ref, w, 0.1, jnp.array([0.0, 0.0, 1.0]))
        ref = ref.replace(K=on * ref.K, D=on * ref.D, lam_d=on * ref.lam_d)
        state, out = ampc.step(params, state, ampc.Inputs(q, qd, ref))
        tau, sol = out.tau, out.solution
        qd = qd + params.dt * ampc.forward_dynamics(model, q, qd, tau, jax.tree.map(lambda a: a[0], ref), params.dt)
        return state, q + params.dt * qd, qd, tau, sol

    q, qd = jnp.stack([q0, q0]), jnp.zeros((2, 7))
    state = jax.vmap(lambda q: ampc.init(params, q, H))(q)
    d0 = float(jnp.linalg.norm(p0 - goal))
    for _ in range(60):
        state, q, qd, tau, sol = tick(state, q, qd, cim)
        assert np.all(np.abs(np.asarray(tau)) <= np.asarray(robots.FR3_TAU_MAX) + 1e-4)
        c = np.asarray(sol.costs)
        assert np.all(np.diff(c, axis=1) <= 1e-3 * np.abs(c[:, :-1]))
    d1 = np.linalg.norm(np.asarray(jax.vmap(model.fk)(q)[0]) - np.asarray(goal), axis=1)
    assert np.all(d1 < 0.35 * d0) and np.all(np.isfinite(np.asarray(q))), d1


def test_batched_ampc_step_has_no_lapack_call():
    """The whole AMPC tick (reference by differential IK, iLQR solve with the eq. 17-18 model),
    vmapped over worlds, lowers to elementwise code only: no LAPACK custom call that could block
    XLA's CPU thread pool at large batches (see cmpjax/geometry/cholesky.py)."""
    model = _fr3_model()
    H, B = 4, 256
    params = _params(model, H)
    q = jnp.broadcast_to(jnp.asarray(robots.FR3_Q_HOME, jnp.float32), (B, 7))
    p0, R0 = model.fk(q[0])

    def tick(q, qd):
        ref = ampc.make_reference(params, ampc.ComplianceParams(), q, jnp.broadcast_to(p0, (H, 3)),
                                  jnp.broadcast_to(R0, (H, 3, 3)), jnp.zeros((H, 6)), 0.1, jnp.array([0.0, 0.0, 1.0]))
        return ampc.step(params, ampc.init(params, q, H), ampc.Inputs(q, qd, ref))[1].tau

    text = jax.jit(jax.vmap(tick)).lower(q, jnp.zeros_like(q)).as_text()
    assert "lapack" not in text.lower() and "custom_call" not in text
