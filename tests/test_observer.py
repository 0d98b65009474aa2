"""Tests for cmpjax.control.observer (Energy tanks eqs. 8-9) against MuJoCo simulations."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from cmpjax.control import observer as obs

# 6-DoF chain: three slides then three hinges about different axes, all with mass (J is square and
# invertible away from singular configurations); gravity on, no damping, no contacts (they would
# rightly appear in the residual), Euler integrator.
ARM_XML = """
<mujoco>
  <option timestep="0.001" integrator="Euler" gravity="0 0 -9.81"><flag contact="disable"/></option>
  <worldbody>
    <body name="b1"><joint name="j1" type="slide" axis="1 0 0"/><geom type="box" size=".05 .05 .05" mass="2"/>
     <body name="b2"><joint name="j2" type="slide" axis="0 1 0"/><geom type="box" size=".05 .05 .05" mass="1.5"/>
      <body name="b3"><joint name="j3" type="slide" axis="0 0 1"/><geom type="box" size=".05 .05 .05" mass="1"/>
       <body name="b4"><joint name="j4" type="hinge" axis="1 0 0"/><geom type="capsule" fromto="0 0 0 0 0 .3" size=".03" mass=".8"/>
        <body name="b5" pos="0 0 .3"><joint name="j5" type="hinge" axis="0 1 0"/><geom type="capsule" fromto="0 0 0 .25 0 0" size=".03" mass=".6"/>
         <body name="b6" pos=".25 0 0"><joint name="j6" type="hinge" axis="0 0 1"/><geom type="capsule" fromto="0 0 0 0 .2 0" size=".02" mass=".4"/>
         </body></body></body></body></body></body>
  </worldbody>
  <actuator>
    <motor joint="j1"/><motor joint="j2"/><motor joint="j3"/><motor joint="j4"/><motor joint="j5"/><motor joint="j6"/>
  </actuator>
</mujoco>
"""


def _simulate(steps, K_o, tau_ext_joint=None, body_wrench=None, body="b6", seed=0):
    """Run MuJoCo with sinusoidal motor torques plus a known external force; feed the observer."""
    m = mujoco.MjModel.from_xml_string(ARM_XML)
    d = mujoco.MjData(m)
    d.qpos[:] = [0.1, -0.05, 0.2, 0.3, -0.4, 0.5]
    d.qvel[:] = [0.05, 0.0, -0.1, 0.2, 0.1, -0.3]
    nv = m.nv
    bid = m.body(body).id
    rng = np.random.default_rng(seed)
    amp, freq = rng.uniform(0.5, 2.0, nv), rng.uniform(0.5, 2.0, nv)
    params = obs.make_params(K_o, m.opt.timestep, n=nv)
    step = jax.jit(lambda s, u: obs.step(params, s, u))

    def measure():
        mujoco.mj_forward(m, d)
        M = np.zeros((nv, nv)); mujoco.mj_fullM(m, d, M)
        return M, d.qfrc_bias.copy(), d.qvel.copy()

    M, bias, qd = measure()
    state = obs.init(params, M, bias, qd)
    rs, truth, jacs = [], [], []
    g = np.array([0.0, 0.0, m.body_subtreemass[1] * 9.81, 0, 0, 0])  # rough gravity compensation
    for k in range(steps):
        t = k * m.opt.timestep
        d.ctrl[:] = amp * np.sin(2 * np.pi * freq * t) + np.where(np.arange(nv) == 2, g[2], 0.0)
        jacp, jacr = np.zeros((3, nv)), np.zeros((3, nv))
        mujoco.mj_jac(m, d, jacp, jacr, d.xipos[bid], bid)
        J = np.vstack([jacp, jacr])
        d.qfrc_applied[:] = 0.0 if tau_ext_joint is None else tau_ext_joint
        d.xfrc_applied[:] = 0.0
        if body_wrench is not None:
            d.xfrc_applied[bid] = body_wrench            # force + torque at the body's centre of mass
        ext = d.qfrc_applied.copy() + (J.T @ body_wrench if body_wrench is not None else 0.0)
        tau = d.ctrl.copy()
        mujoco.mj_step(m, d)
        M, bias, qd = measure()
        state, r = step(state, obs.Inputs(mass=M, bias=bias, qd=qd, tau_prev=tau))
        rs.append(np.asarray(r)); truth.append(ext); jacs.append(J)
    return np.array(rs), np.array(truth), np.array(jacs), m.opt.timestep


def test_residual_converges_at_rate_K_o(x64):
    tau_ext = np.array([1.0, -2.0, 0.5, 0.3, -0.2, 0.1])
    K_o = np.array([50.0, 50.0, 100.0, 100.0, 20.0, 200.0])
    steps = 300
    r, truth, _, dt = _simulate(steps, K_o, tau_ext_joint=tau_ext)
    k = np.arange(1, steps + 1)[:, None]
    expected = tau_ext * (1.0 - (1.0 - K_o * dt) ** k)        # discrete first-order lag, rate K_o
    np.testing.assert_allclose(r, expected, atol=1e-8)
    t = k * dt
    np.testing.assert_allclose(r, tau_ext * (1.0 - np.exp(-K_o * t)), atol=0.03 * np.abs(tau_ext).max())
    np.testing.assert_allclose(r[-1], tau_ext, atol=1e-3)


def test_body_wrench_seen_through_jacobian(x64):
    """External wrench on the last link (contact anywhere on the arm): residual tracks J^T F, eq. 9 returns F."""
    F = np.array([2.0, -1.0, 3.0, 0.2, -0.1, 0.3])
    K_o = 200.0
    r, truth, J, dt = _simulate(500, K_o, body_wrench=F)
    # exact recursion r_k = r_{k-1} + K_o dt (tau_ext,k-1 - r_{k-1}) with the time-varying J^T F
    rec = np.zeros(6); ref = []
    for te in truth:
        rec = rec + K_o * dt * (te - rec); ref.append(rec.copy())
    np.testing.assert_allclose(r, np.array(ref), atol=1e-7)
    F_hat = np.asarray(obs.wrench_estimate(J[-1], r[-1]))
    np.testing.assert_allclose(F_hat, F, atol=0.05)
    assert np.linalg.norm(truth[-1] - truth[0]) > 0.01       # the arm moved: J^T F was not constant


def test_wrench_estimate_is_pseudo_inverse(x64):
    rng = np.random.default_rng(0)
    J = rng.normal(size=(6, 7))                              # redundant arm: J^T (7x6) has full column rank
    F = rng.normal(size=6)
    np.testing.assert_allclose(obs.wrench_estimate(J, J.T @ F), F, atol=1e-10)
    J3 = rng.normal(size=(6, 3))                             # fewer joints than wrench DoFs: minimum-norm F
    r = rng.normal(size=3)
    np.testing.assert_allclose(obs.wrench_estimate(J3, r), np.linalg.lstsq(J3.T, r, rcond=None)[0], atol=1e-10)
    batch = obs.wrench_estimate(np.stack([J, J]), np.stack([J.T @ F, 2 * J.T @ F]))
    np.testing.assert_allclose(batch[1], 2 * F, atol=1e-9)


def test_invalid_measurement_holds():
    p = obs.make_params(10.0, 0.01, n=2)
    st = obs.init(p, jnp.eye(2), jnp.zeros(2), jnp.zeros(2))
    st, r1 = obs.step(p, st, obs.Inputs(mass=jnp.eye(2), bias=jnp.zeros(2), qd=jnp.ones(2), tau_prev=jnp.zeros(2)))
    st2, r2 = obs.step(p, st, obs.Inputs(mass=jnp.eye(2), bias=jnp.zeros(2), qd=jnp.array([jnp.nan, 0.0]),
                                                 tau_prev=jnp.zeros(2)))
    np.testing.assert_allclose(r2, r1)
    assert np.all(np.isfinite(np.asarray(st2.integral)))


def test_bad_params_and_shapes():
    with pytest.raises(ValueError, match="K_o"):
        obs.make_params(3000.0, 0.001, n=2)
    with pytest.raises(ValueError, match="joint count"):
        obs.make_params(1.0, 0.001)
    p = obs.make_params(1.0, 0.001, n=3)
    with pytest.raises(ValueError, match="mass"):
        obs.init(p, jnp.eye(2), jnp.zeros(3), jnp.zeros(3))
