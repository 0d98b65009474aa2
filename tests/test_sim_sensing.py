"""Wrench sensing: recovers a known TCP wrench (MuJoCo's own xfrc projection), contact
equilibrium, and the bias / noise / low-pass sensor model."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from cmpjax.control import impedance as imp
from cmpjax.sim import robots, rollout as ro, sensing
from cmpjax.sim.backends import make_backend
from cmpjax.sim.backends.common import external_torque
from cmpjax.sim.tasks.base import FreeSpaceTask
from cmpjax.control.robot_state import RobotState


def test_fr3_wrench_recovered_from_applied_tcp_wrench(x64, rng):
    """xfrc_applied (MuJoCo projects it itself) -> tau_ext -> wrench estimate == applied, 1e-8."""
    spec, info = robots.robot_spec("fr3")
    m = spec.compile()
    d = mujoco.MjData(m)
    tool = m.body("fr3_tool").id
    sid = m.site("tcp").id
    for _ in range(5):
        d.qpos[:] = rng.uniform(np.array(info.q_min) + 0.3, np.array(info.q_max) - 0.3)
        F, T = rng.normal(size=3) * 10, rng.normal(size=3)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        # xfrc acts at the body COM: move the TCP wrench there.
        d.xfrc_applied[tool] = np.concatenate([F, T + np.cross(d.site_xpos[sid] - d.xipos[tool], F)])
        d.ctrl[:] = rng.normal(size=7)            # actuation must not leak into tau_ext
        mujoco.mj_forward(m, d)
        raw = {k: np.array(getattr(d, k)) for k in ("qfrc_smooth", "qfrc_constraint", "qfrc_passive",
                                                     "qfrc_actuator", "qfrc_bias")}
        tau_ext = np.asarray(external_torque(raw))
        jac = np.zeros((6, 7))
        mujoco.mj_jacSite(m, d, jac[:3], jac[3:], sid)
        w = sensing.wrench_from_torque(jnp.asarray(jac), jnp.asarray(tau_ext), 0.0)
        np.testing.assert_allclose(w, np.concatenate([F, T]), rtol=1e-8, atol=1e-8)


def test_tool_contact_equilibrium_wrench_and_contact_force():
    """Flat pad pushed down by 12 N / 20 N feed-forward: sensed F_z = summed normal force = push."""
    task = FreeSpaceTask("tool", floor=True, robot_kwargs=dict(tip="flat", pos=(0.0, 0.0, 0.052),
                                                                 tip_radius=0.02, tip_length=0.05))
    be = make_backend("mujoco", task, n_threads=1)
    B = 2
    phys = task.sample_physics(jax.random.PRNGKey(0), B)
    obs0 = be.observe(be.reset(phys))
    push = jnp.array([[0, 0, -12.0, 0, 0, 0], [0, 0, -20.0, 0, 0, 0]])   # robot on environment

    def executor(es, plan, obs, wrench, t, key):
        return es, imp.impedance_ref(obs0.robot.tcp_pos[es], obs0.robot.tcp_quat[es],
                                     jnp.diag(jnp.array([2000.0, 2000.0, 0.0])), 50.0, wrench_ff=push[es])

    res = ro.rollout(be, task, phys, lambda ps, o, k: (ps, ()), executor, key=jax.random.PRNGKey(0),
                     impedance_params=imp.impedance_params(task.robot_info), executor_state0=jnp.arange(B),
                     states_batched=True, duration_s=0.5, log_every=10)
    w = np.asarray(res.log.wrench[:, -1])
    np.testing.assert_allclose(w[:, :3], -np.asarray(push[:, :3]), rtol=0.02, atol=0.05)
    np.testing.assert_allclose(res.log.contact_force[:, -1, 0], -np.asarray(push[:, 2]), rtol=0.02)
    assert np.all(res.log.contact_force[:, 0, 0] == 0)   # it started just above the floor


def test_bias_noise_and_lowpass():
    st = RobotState(q=jnp.zeros(6), qd=jnp.zeros(6), tcp_pos=jnp.zeros(3), tcp_quat=jnp.array([1.0, 0, 0, 0]),
                    tcp_vel=jnp.zeros(6), jac=jnp.eye(6), mass=jnp.eye(6), bias=jnp.zeros(6),
                    tau_ext=jnp.array([3.0, 0, 0, 0, 0, 0]))
    dt, fc = 0.001, 5.0
    p = sensing.sensing_params(dt=dt, bias=(0.5, 0, 0, 0, 0, 0), cutoff_hz=fc)
    s = sensing.init(p)
    # A first sample initialises the filter; then a step 3 -> 0 decays like exp(-2 pi fc t).
    s, w0 = sensing.estimate_wrench(p, st, jax.random.PRNGKey(0), s)
    np.testing.assert_allclose(w0[0], 3.5, rtol=1e-6)
    st0 = st.replace(tau_ext=jnp.zeros(6))
    ws = []
    for k in range(100):
        s, w = sensing.estimate_wrench(p, st0, jax.random.PRNGKey(k), s)
        ws.append(float(w[0]))
    t = dt * np.arange(1, 101)
    np.testing.assert_allclose(ws, 0.5 + 3.0 * np.exp(-2 * np.pi * fc * t), rtol=1e-4)
    # Noise: unfiltered std matches, mean = truth + bias.
    pn = sensing.sensing_params(dt=dt, noise_std=(2.0,) * 6)
    keys = jax.random.split(jax.random.PRNGKey(3), 4000)
    _, wn = jax.vmap(lambda k: sensing.estimate_wrench(pn, st, k, sensing.init(pn)))(keys)
    np.testing.assert_allclose(np.std(wn, 0), 2.0, rtol=0.05)
    np.testing.assert_allclose(np.mean(wn, 0), [3.0, 0, 0, 0, 0, 0], atol=0.1)
    # Non-finite torque holds the last value.
    s2, w2 = sensing.estimate_wrench(p, st.replace(tau_ext=jnp.full(6, jnp.nan)), jax.random.PRNGKey(0), s)
    np.testing.assert_allclose(w2, s.wrench)
