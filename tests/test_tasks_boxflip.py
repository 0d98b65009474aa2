"""BoxFlip scene: conditions, randomisation, physics of the heavy box, expert vs do-nothing."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cmpjax.sim import experts
from cmpjax.sim.tasks import boxflip as bf
from cmpjax.sim.tasks import get_task

TASK = get_task("boxflip")


def test_heavy_condition_same_look_five_times_mass():
    m0, m1 = TASK.model("nominal"), TASK.model("challenging")
    assert (m0.nq, m0.nv, m0.ngeom, m0.nbody) == (m1.nq, m1.nv, m1.ngeom, m1.nbody)
    np.testing.assert_array_equal(m0.geom_size, m1.geom_size)
    np.testing.assert_array_equal(m0.geom_rgba, m1.geom_rgba)
    b = m0.body("box").id
    assert m1.body_mass[b] == pytest.approx(5 * m0.body_mass[b])
    np.testing.assert_allclose(m1.body_inertia[b], 5 * m0.body_inertia[b], rtol=1e-6)
    # everything else untouched
    other = np.arange(m0.nbody) != b
    np.testing.assert_array_equal(m0.body_mass[other], m1.body_mass[other])
    with pytest.raises(ValueError, match="condition"):
        TASK.build_spec("icy")


def test_sample_physics_ranges_and_determinism():
    key = jax.random.PRNGKey(3)
    p = TASK.sample_physics(key, 64)
    m = TASK.model()
    assert p.qpos0.shape == (64, m.nq) and p.qvel0.shape == (64, m.nv)
    a = m.jnt_qposadr[m.joint("box_free").id]
    x, y = np.asarray(p.qpos0[:, a]), np.asarray(p.qpos0[:, a + 1])
    gap = bf.STEP_X - bf.BOX_L / 2 - x
    assert gap.min() >= -1e-7 and gap.max() <= TASK.gap_max + 1e-7 and gap.std() > 0
    assert np.abs(y).max() <= TASK.y_range + 1e-7
    yaw = Rotation.from_quat(np.asarray(p.qpos0[:, a + 3:a + 7])[:, [1, 2, 3, 0]]).as_euler("xyz")[:, 2]
    assert np.abs(yaw).max() <= TASK.yaw_range + 1e-6
    t = m.jnt_qposadr[m.joint("tool_y").id]
    assert np.abs(np.asarray(p.qpos0[:, t]) - y).max() <= TASK.tool_jitter + 1e-6     # tool faces the box
    np.testing.assert_array_equal(p.qpos0, TASK.sample_physics(key, 64).qpos0)
    assert not np.array_equal(p.qpos0, TASK.sample_physics(jax.random.PRNGKey(4), 64).qpos0)
    heavy = TASK.sample_physics(key, 64, "heavy")
    b = m.body("box").id
    np.testing.assert_allclose(heavy.model["body_mass"][:, b], 5 * p.model["body_mass"][:, b], rtol=1e-6)


def test_flip_angle_and_observation():
    th = np.linspace(-0.3, 2.0, 7)
    q = Rotation.from_rotvec(np.stack([0 * th, th, 0 * th], -1)).as_quat()[:, [3, 0, 1, 2]]
    obs = experts.initial_obs(TASK, "nominal", TASK.sample_physics(jax.random.PRNGKey(0), 1))
    o1 = jax.tree_util.tree_map(lambda x: x[0], obs)
    got = jax.vmap(lambda qq: TASK.flip_angle(o1.replace(body_quat=qq[None])))(jnp.asarray(q, jnp.float32))
    np.testing.assert_allclose(got, th, atol=1e-5)
    v = TASK.observe(o1)
    assert v.shape == (14,) and np.all(np.isfinite(v))
    assert float(TASK.flip_angle(o1)) == pytest.approx(0.0, abs=1e-4)


def test_expert_flips_and_do_nothing_fails():
    """Expert in 2 worlds, the do-nothing (hold) policy in a third, one batch."""
    phys = TASK.sample_physics(jax.random.PRNGKey(1), 3)
    ctl = experts.Either(experts.get_expert(TASK), experts.Hold())
    s0 = ctl.init_state(jnp.array([True, True, False]), experts.initial_obs(TASK, "nominal", phys))
    res = experts.run(TASK, "nominal", phys, ctl, state0=s0)
    assert np.asarray(res.success).tolist() == [True, True, False]
    ang = np.degrees(np.asarray(jax.vmap(TASK.flip_angle)(res.final_obs)))
    assert np.all(ang[:2] > 85) and abs(ang[2]) < 1.0
    e = res.log.events
    assert np.asarray(e.contact)[:2].any(1).all() and not np.asarray(e.contact)[2].any()
    assert not np.asarray(e.contact_lost)[:2].any()
    rec = experts.recording(res)
    assert rec.tcp_pos.shape == (3, int(round(TASK.max_time_s / TASK.control_dt)), 3)
    # the expert pushes: the sensed reaction on the robot points against the push (-x)
    assert np.asarray(rec.wrench)[:2, :, 0].min() < -1.0


def test_heavy_box_resists_a_push_that_flips_the_nominal_one():
    """Closed-form statics: tipping about the ledge corner needs F > m g (L/2) / (H - h_step)
    (2.9 N nominal, 14.7 N heavy). A push capped at 8 N flips the nominal box, not the heavy one."""
    need = [bf.BOX_MASS * k * 9.81 * (bf.BOX_L / 2) / (bf.BOX_H - bf.STEP_H) for k in (1.0, 5.0)]
    assert need[0] < 8.0 < need[1]
    capped = experts.get_expert(TASK, f_max=8.0)
    prog = {}
    for cond in ("nominal", "heavy"):
        phys = TASK.sample_physics(jax.random.PRNGKey(2), 1, cond)
        res = experts.run(TASK, cond, phys, capped, duration_s=1.6)
        prog[cond] = float(np.asarray(res.log.events.progress).max())
    assert prog["nominal"] > 0.1 and prog["heavy"] < 0.02, prog


def test_box_falls_back_when_support_ends_before_the_balance_angle():
    """Support must be kept through the pivot: the expert letting go 15 deg before the balance angle
    (~69 deg) leaves the box lying again; letting go 6 deg after it (its default) flips it."""
    phys = TASK.sample_physics(jax.random.PRNGKey(3), 2)
    early = experts.get_expert(TASK, release_margin=math.radians(-15.0))
    res = experts.run(TASK, "nominal", phys, early)
    peak = np.degrees(np.asarray(res.log.events.progress).max(1) * 90.0)
    final = np.degrees(np.asarray(jax.vmap(TASK.flip_angle)(res.final_obs)))
    assert np.all(peak > 45.0) and np.all(final < 5.0) and not np.asarray(res.success).any(), (peak, final)
    assert np.asarray(experts.run(TASK, "nominal", phys, experts.get_expert(TASK)).success).all()


# ------------------------------------------------------------------ FR3 variant
FR3_TASK = get_task("boxflip_fr3")


def _fk_tcp(task, qpos):
    import mujoco
    m = task.model("nominal")
    d = mujoco.MjData(m)
    d.qpos[:] = qpos
    mujoco.mj_forward(m, d)
    return d.site_xpos[m.site("tcp").id].copy(), d.site_xmat[m.site("tcp").id].reshape(3, 3).copy(), d


def test_fr3_variant_starts_at_the_tool_pose_relative_to_the_fixture():
    """IK start (checked by MuJoCo forward kinematics): TCP at the tool task's start relative to the
    box, finger along +x, within joint limits; a 5 mm offset through the first-order IK lands within
    0.3 mm of its target; sampled worlds start near the nominal pose without robot contact."""
    q0, _ = FR3_TASK._fr3_start()
    m = FR3_TASK.model("nominal")
    qpos = m.qpos0.copy()
    adr = [m.jnt_qposadr[m.joint(j).id] for j in FR3_TASK.robot_info.joints]
    qpos[adr] = q0
    p, R, _ = _fk_tcp(FR3_TASK, qpos)
    np.testing.assert_allclose(p, FR3_TASK.tcp_start(), atol=1e-4)
    np.testing.assert_allclose(R[:, 2], [1.0, 0.0, 0.0], atol=1e-3)
    np.testing.assert_allclose(FR3_TASK.tcp_start() - np.asarray(bf.FR3_ORIGIN), bf.TOOL_START, atol=1e-12)
    info = FR3_TASK.robot_info
    assert np.all(q0 > np.array(info.q_min)) and np.all(q0 < np.array(info.q_max))
    np.testing.assert_allclose(info.q_home, q0)                     # nullspace posture = start
    _, Jinv = FR3_TASK._fr3_start()
    dx = np.array([0.004, -0.003, 0.002])                          # a start-jitter-sized offset
    qpos1 = qpos.copy()
    qpos1[adr] = q0 + Jinv @ dx
    p1, R1, _ = _fk_tcp(FR3_TASK, qpos1)
    np.testing.assert_allclose(p1, FR3_TASK.tcp_start() + dx, atol=3e-4)
    np.testing.assert_allclose(R1[:, 2], [1.0, 0.0, 0.0], atol=5e-3)
    phys = FR3_TASK.sample_physics(jax.random.PRNGKey(3), 6)
    robot_bodies = {m.body(f"fr3_link{k}").id for k in range(8)} | {m.body("fr3_tool").id}
    robot_geoms = {i for i in range(m.ngeom) if m.geom_bodyid[i] in robot_bodies}
    for w in range(6):
        p, _, d = _fk_tcp(FR3_TASK, np.asarray(phys.qpos0[w], float))
        assert np.all(np.abs(p - FR3_TASK.tcp_start()) <= FR3_TASK.y_range + FR3_TASK.tool_jitter + 3e-4)
        assert not any(d.contact[c].geom1 in robot_geoms or d.contact[c].geom2 in robot_geoms for c in range(d.ncon))


@pytest.mark.slow
def test_fr3_backend_parity_through_first_contact():
    """FR3 expert, 1.2 s (contact from ~0.95 s): float32 MJX vs float64 C MuJoCo, on 2 cores.
    The mjx backend's default (``level_barriers="auto"``) puts an optimization barrier between the
    levels of this depth-9 tree (``sim.backends.mjx``, benchmarks/bench_mjx_depth.py). The suite
    compiles at XLA optimisation level 0 (conftest), where the fused loops inside each level run
    unoptimised: there one FR3 step over 2 worlds took 0.196 s with barriers, 0.064 s with fusion
    off and 0.050 s with both (benchmarks/results/cpu-2core-2026-12-17/mjx_fr3_opt0.json), so this
    test turns fusion off as well: 4.0 min, against 10.9 min with barriers only and 6.6 min with
    fusion off only.
    Finger-box force within 10%; the box-step (box-box) contact force differed by 18% in the last
    ticks (MJX and C place box-box contact points differently), so that pair gets 25%."""
    from cmpjax.sim.backends import make_backend
    from cmpjax.sim.backends.mjx import DEEP_TREE_OPTIONS
    phys = FR3_TASK.sample_physics(jax.random.PRNGKey(0), 2)
    ctrl = experts.get_expert(FR3_TASK)
    ref = experts.run(FR3_TASK, "nominal", phys, ctrl, duration_s=1.2)
    be = make_backend("mjx", FR3_TASK, compiler_options=DEEP_TREE_OPTIONS)
    assert be.level_barriers
    res = experts.run(FR3_TASK, "nominal", phys, ctrl, duration_s=1.2, backend=be)
    assert not np.asarray(res.failed).any() and not np.asarray(ref.failed).any()
    assert np.all(np.asarray(ref.log.contact_force)[:, -1, 0] > 0.5)        # contact reached
    np.testing.assert_allclose(res.log.tcp_pos, ref.log.tcp_pos, atol=1e-3)
    f, f_ref = np.asarray(res.log.contact_force[:, -10:]), np.asarray(ref.log.contact_force[:, -10:])
    np.testing.assert_allclose(f[..., 0], f_ref[..., 0], rtol=0.1, atol=0.5)
    np.testing.assert_allclose(f[..., 1], f_ref[..., 1], rtol=0.25, atol=0.5)
