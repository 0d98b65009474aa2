"""Bimanual foam-in-box (cmpjax.sim.tasks.foam) and two robots in one scene: each arm's observation
against MuJoCo's own site Jacobian and mass matrix, a two-arm scene's first arm against the same
arm alone, the strip held straight at the start, bent into a U and pressed onto the box when
lowered too far.
The registry test (test_task_registry.py) runs the expert against a do-nothing policy in both
conditions; test_dq_cmp_foam.py checks the bent strip against Newton."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from cmpjax.control import impedance
from cmpjax.sim import experts, robots, rollout
from cmpjax.sim.backends import make_backend
from cmpjax.sim.tasks import foam, get_task
from cmpjax.sim.tasks.base import FreeSpaceTask


class TwoArms(FreeSpaceTask):
    """Two bare FR3s: the first at the origin as in ``FreeSpaceTask("fr3")``, the second far off."""

    def __init__(self):
        super().__init__("fr3", floor=False, max_time_s=0.2)
        self.name = "two_fr3"

    @property
    def robot_infos(self):
        return (robots.fr3_info(), robots.fr3_info(prefix="r_"))

    def build_spec(self, condition="nominal"):
        spec = super().build_spec(condition)
        robots.add_fr3(spec, prefix="r_", base_pos=(0.0, 1.5, 0.0), base_quat=(0.0, 0.0, 0.0, 1.0))
        return spec

    def observe(self, obs):
        r = obs.robot
        return jnp.concatenate([r.q.reshape(-1), r.tcp_pos.reshape(-1)])

    def sample_physics(self, key, n_worlds, condition="nominal"):
        phys = super().sample_physics(key, n_worlds, condition)
        m = self.build_spec().compile()
        adr = [m.jnt_qposadr[m.joint(j).id] for j in self.robot_infos[1].joints]
        return phys.replace(qpos0=phys.qpos0.at[:, np.asarray(adr)].set(jnp.asarray(robots.FR3_Q_HOME) + 0.3))


def _wiggle(es, plan, obs, wrench, t, key):
    """Each arm tracks its start pose plus a 2 cm circle (one arm, or (A,) arms)."""
    pos0, quat0 = es
    w = 2 * jnp.pi * 5.0 * obs.time
    d = 0.02 * jnp.array([jnp.sin(w), jnp.cos(w) - 1.0, 0.0])
    ref = lambda p, q: impedance.impedance_ref(p + d, q, 600.0 * jnp.eye(3), 30.0 * jnp.eye(3))
    return es, (ref if pos0.ndim == 1 else jax.vmap(ref))(pos0, quat0)


def _run(task):
    be = make_backend("mujoco", task, n_threads=1)
    phys = task.sample_physics(jax.random.PRNGKey(0), 2)
    obs0 = be.observe(be.reset(phys))
    ip = impedance.impedance_params_per_arm(task.robot_infos, control_dt=task.control_dt)
    return be, rollout.rollout(be, task, phys, lambda ps, o, k: (ps, ()), _wiggle, key=jax.random.PRNGKey(1),
                               impedance_params=ip, executor_state0=(obs0.robot.tcp_pos, obs0.robot.tcp_quat),
                               states_batched=True, log_every=5)


def test_each_arm_observes_its_own_jacobian_and_mass_block():
    task = TwoArms()
    be = make_backend("mujoco", task, n_threads=1)
    phys = task.sample_physics(jax.random.PRNGKey(0), 1)
    obs = be.observe(be.reset(phys))
    m, d = be.model, mujoco.MjData(be.model)
    d.qpos[:] = np.asarray(phys.qpos0[0], np.float64)
    mujoco.mj_forward(m, d)
    M = np.zeros((m.nv, m.nv))
    mujoco.mj_fullM(m, d, M)
    for a, info in enumerate(task.robot_infos):
        dof = [m.jnt_dofadr[m.joint(j).id] for j in info.joints]
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, m.site(info.tcp_site).id)
        np.testing.assert_allclose(obs.robot.jac[0, a], np.concatenate([jp, jr])[:, dof], atol=1e-5)
        np.testing.assert_allclose(obs.robot.mass[0, a], M[np.ix_(dof, dof)], atol=1e-5)
        np.testing.assert_allclose(obs.robot.tcp_pos[0, a], d.site_xpos[m.site(info.tcp_site).id], atol=1e-6)
    assert obs.robot.q.shape == (1, 2, 7)


def test_first_of_two_arms_moves_as_the_arm_alone():
    """The second arm (elsewhere, its own controller) changes nothing for the first: the same
    closed loop alone and beside it gives the same trajectory and torques."""
    _, both = _run(TwoArms())
    _, alone = _run(FreeSpaceTask("fr3", floor=False, max_time_s=0.2))
    assert both.log.tcp_pos.shape == alone.log.tcp_pos.shape[:2] + (2, 3)
    np.testing.assert_allclose(both.log.tcp_pos[:, :, 0], alone.log.tcp_pos, atol=1e-6)
    np.testing.assert_allclose(both.log.tau[:, :, 0], alone.log.tau, atol=1e-4)
    moved = np.ptp(np.asarray(both.log.tcp_pos[:, :, :, 0]), axis=1)      # (B, arm) x range
    assert (moved[:, 1] > 0.5 * moved[:, 0]).all() and (moved > 0.002).all()   # the second arm ran its own circle


def test_multi_arm_rollout_refuses_single_arm_impedance_params():
    task = TwoArms()
    be = make_backend("mujoco", task, n_threads=1)
    with pytest.raises(ValueError, match="one set per arm"):
        rollout.rollout(be, task, task.sample_physics(jax.random.PRNGKey(0), 1), lambda ps, o, k: (ps, ()), _wiggle,
                        key=jax.random.PRNGKey(0), impedance_params=impedance.impedance_params(task.robot_info))


def test_strip_is_held_straight_at_the_start_and_too_deep_hits_the_box():
    """The welds hold the strip straight where each world starts (no preload), and the same bend
    pushed 6 cm deeper presses the strip onto the box floor (the box's contact force is sensed)."""
    task = get_task("foam")
    phys = task.sample_physics(jax.random.PRNGKey(3), 1)
    be = make_backend("mujoco", task, n_threads=1)
    obs0 = be.observe(be.reset(phys))
    bp = np.asarray(obs0.body_pos[0])
    np.testing.assert_allclose(np.diff(bp, axis=0).__abs__().sum(-1).std(), 0.0, atol=1e-4)   # evenly spaced, straight
    np.testing.assert_allclose(np.linalg.norm(bp[-1] - bp[0]), (foam.N_SEG - 1) * foam.SEG_L, atol=1e-4)
    np.testing.assert_allclose(np.abs(np.asarray(obs0.robot.tau_ext)).max(), 0.0, atol=0.2)  # only the strip's weight
    deep = experts.get_expert(task)
    deep.insert = (deep.insert[0] - jnp.array([0.0, 0.0, 0.06]), deep.insert[1])
    res = experts.run(task, "nominal", phys, deep, backend=be)
    assert float(res.event_state[0]) > 1.0
    # Bent under its springs into a U: the two end segments half a turn apart (|cos(angle / 2)| = 0).
    q_end = np.asarray(res.final_obs.body_quat[0, [0, -1]])
    assert abs(float(np.sum(q_end[0] * q_end[1]))) < 0.05


@pytest.mark.slow
def test_mjx_matches_mujoco_while_bending():
    """The bimanual scene on both backends (the first 0.2 s of the bend, both arms and the strip's
    welds and springs at work; the Python loop of jitted ticks, which compiles far faster than one
    scanned episode on a CPU): same TCP paths to tens of um, same per-arm wrench to 0.05 N."""
    from cmpjax.sim import backends
    from cmpjax.sim.backends.mjx import DEEP_TREE_OPTIONS
    task = get_task("foam")
    phys = task.physics_at(*(a[None] for a in task.nominal_start()))
    expert = experts.get_expert(task)
    ip = impedance.impedance_params_per_arm(task.robot_infos, control_dt=task.control_dt)
    out, opts = {}, {"mujoco": {}, "mjx": {"compiler_options": DEEP_TREE_OPTIONS}}   # fusion off: the deep tree
    for kind in ("mujoco", "mjx"):
        be = backends.make_backend(kind, task, **opts[kind])
        s0 = jax.vmap(expert.init)(be.observe(be.reset(phys)))
        out[kind] = rollout.rollout(be, task, phys, lambda ps, o, k: (ps, ()),
                                    lambda es, plan, obs, w, t, k: expert.step(es, obs, w), key=jax.random.PRNGKey(0),
                                    impedance_params=ip, executor_state0=s0, states_batched=True, duration_s=0.2,
                                    scan=False)
    a, b = out["mujoco"], out["mjx"]
    assert np.abs(np.asarray(a.log.wrench[0, -1, :, 1])).min() > 0.2        # the strip already pushes back
    np.testing.assert_allclose(np.asarray(b.log.tcp_pos), np.asarray(a.log.tcp_pos), atol=5e-5)
    np.testing.assert_allclose(np.asarray(b.log.wrench), np.asarray(a.log.wrench), atol=0.05)
