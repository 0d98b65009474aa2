"""Shoe-sole detachment scene (cmpjax.sim.tasks.shoe): the adhesive's traction-separation law
against its closed form, the grasp weld against MuJoCo's own constraint residual, and the peel in
closed loop (the scripted expert releases the segments one after another, heel to toe).
The registry test (test_task_registry.py) runs the expert against a do-nothing policy."""
import copy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from cmpjax.sim import experts
from cmpjax.sim.tasks import get_task
from cmpjax.sim.tasks import shoe


def test_traction_separation_law_is_bilinear_and_irreversible():
    task = get_task("shoe")
    k, d0, df = shoe.GLUE_K, shoe.GLUE_DELTA0, shoe.GLUE_DELTAF
    z = np.linspace(0.0, 1.5 * df, 301)
    q = np.zeros((z.size, shoe.N_GLUED, 6), np.float32)
    q[:, :, 2] = z[:, None]
    # Monotone opening: the damage state is the opening itself.
    D = np.asarray(shoe.opening(jnp.asarray(q)))
    np.testing.assert_allclose(D[:, 0], z, atol=1e-6)
    F = -np.asarray(jax.vmap(lambda qq, dd: task.glue_force(k, qq, jnp.zeros_like(qq), dd))(jnp.asarray(q), jnp.asarray(D)))[:, 0, 2]
    expect = np.where(z <= d0, k * z, np.where(z < df, k * d0 * (df - z) / (df - d0), 0.0))
    np.testing.assert_allclose(F, expect, atol=1e-3 * k * d0)
    assert abs(F.max() - k * d0) < 0.01 * k * d0            # peak force k delta_0
    # Unloading after damage follows the secant to the origin (no healing): back at half the opening.
    D_mid = 0.5 * (d0 + df)
    f_back = -task.glue_force(k, jnp.asarray(q[150] * 0.5), jnp.zeros((shoe.N_GLUED, 6)), jnp.full((shoe.N_GLUED,), D_mid))
    scale = 1.0 - float(shoe.release_damage(D_mid, d0, df))
    np.testing.assert_allclose(float(f_back[0, 2]), scale * k * 0.5 * float(z[150]), rtol=1e-5)


def test_grasp_weld_holds_the_tab_where_it_lies():
    """For random start poses, MuJoCo's own weld residual is zero at the initial state and the arm's
    TCP is at the requested pose (IK)."""
    task = get_task("shoe")
    pos, quat = task.start_poses(jax.random.PRNGKey(3), 4)
    phys = task.physics_at(pos, quat)
    m = copy.copy(task.model())
    e = m.equality("grasp").id
    for i in range(4):
        m.eq_data[:] = np.asarray(phys.model["eq_data"][i])
        d = mujoco.MjData(m)
        d.qpos[:] = np.asarray(phys.qpos0[i])
        mujoco.mj_forward(m, d)
        rows = np.nonzero((d.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY) & (d.efc_id == e))[0]
        assert rows.size == 6
        assert np.abs(d.efc_pos[rows]).max() < 1e-5
        np.testing.assert_allclose(d.site_xpos[m.site("tcp").id], pos[i], atol=2e-4)
        assert not (d.contact.geom == m.geom("shoe").id).any()   # the gripper starts clear of the shoe


@pytest.fixture(scope="module")
def expert_run():
    task = get_task("shoe")
    phys = task.physics_at(*(a[None] for a in task.nominal_start()))
    return task, experts.run(task, "nominal", phys, experts.get_expert(task))


def test_sole_peels_progressively_heel_to_toe(expert_run):
    task, res = expert_run
    assert bool(res.success[0])
    prog = np.asarray(res.log.events.progress[0])
    t = np.arange(prog.size) * task.control_dt
    release_t = [t[np.argmax(prog >= (k + 1) / shoe.N_GLUED - 1e-6)] for k in range(shoe.N_GLUED)]
    gaps = np.diff(release_t)
    assert (gaps > 0.1).all(), release_t          # one segment at a time, not all at once
    force = np.linalg.norm(np.asarray(res.log.wrench[0, :, :3]), axis=-1)
    # The pull peaks while a segment lets go (several N) and drops to the sole's weight after.
    assert force[t < release_t[-1]].max() > 5.0
    weight = (shoe.N_GLUED + 1) * shoe.SEG_MASS * 9.81
    np.testing.assert_allclose(force[-50:].mean(), weight, rtol=0.1)
    peak = float(task.peak_shoe_force(jax.tree_util.tree_map(lambda a: a[0], res.event_state), shoe.GLUE_K))
    assert 5.0 < peak < task.shoe_force_limit


def test_strong_adhesion_condition_is_stronger():
    task = get_task("shoe")
    k_n = float(task.sample_physics(jax.random.PRNGKey(0), 1, "nominal").extra["glue_k"][0])
    k_s = float(task.sample_physics(jax.random.PRNGKey(0), 1, "challenging").extra["glue_k"][0])
    assert k_s == pytest.approx(shoe.STRONG_FACTOR * k_n)
    with pytest.raises(ValueError, match="condition must be one of"):
        task.sample_physics(jax.random.PRNGKey(0), 1, "slippery")


@pytest.mark.slow
def test_mjx_matches_mujoco_through_the_first_release():
    """The scene on both backends (1.2 s of the peel: the first segment lets go): same TCP path to a
    few um and the same sensed wrench to 0.05 N, the adhesive's damage state alike."""
    from cmpjax.sim import backends
    task = get_task("shoe")
    phys = task.physics_at(*(a[None] for a in task.nominal_start()))
    out = {k: experts.run(task, "nominal", phys, experts.get_expert(task), backend=backends.make_backend(k, task),
                          duration_s=1.2) for k in ("mujoco", "mjx")}
    a, b = out["mujoco"], out["mjx"]
    assert float(np.asarray(a.event_state[0])[0, 0]) > shoe.GLUE_DELTAF        # the heel segment is off
    np.testing.assert_allclose(np.asarray(b.log.tcp_pos), np.asarray(a.log.tcp_pos), atol=5e-5)
    np.testing.assert_allclose(np.asarray(b.log.wrench), np.asarray(a.log.wrench), atol=0.05)
    np.testing.assert_allclose(np.asarray(b.event_state[0]), np.asarray(a.event_state[0]), atol=1e-4)
