"""LEGO insertion scene: clearance geometry, diagonal start, jamming physics, expert vs do-nothing."""
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cmpjax.sim import experts
from cmpjax.sim.tasks import get_task
from cmpjax.sim.tasks import lego

TASK = get_task("lego")


def test_submillimetre_clearance_and_chamfer_geometry():
    m = TASK.model()
    inner = m.geom_pos[m.geom("brick_wall_px").id, 0] - m.geom_size[m.geom("brick_wall_px").id, 0]
    post = m.geom_size[m.geom("post_base").id, 0]
    clearance = inner - post
    assert 0 < clearance < 1e-3 and clearance == pytest.approx(lego.CLEARANCE / 2, abs=1e-9)
    for g in ("px", "nx", "py", "ny"):
        q = m.geom_quat[m.geom(f"post_chamfer_{g}").id]
        ang = Rotation.from_quat(q[[1, 2, 3, 0]]).magnitude()
        assert ang == pytest.approx(math.pi / 4, abs=1e-6)
    assert all(m.geom_type[i] in (6, 0) for i in range(m.ngeom))   # boxes and the table plane only


def test_diagonal_condition_start_ranges():
    m = TASK.model()
    t, rz = m.jnt_qposadr[m.joint("tool_x").id], m.jnt_qposadr[m.joint("tool_rz").id]
    b = m.body("post").id
    cases = (("nominal", (0.0, TASK.nominal_offset * math.sqrt(2)), (0.0, TASK.nominal_yaw)),
             ("diagonal", TASK.diagonal_offset, TASK.diagonal_yaw))
    for cond, (lo, hi), (ylo, yhi) in cases:
        p = TASK.sample_physics(jax.random.PRNGKey(0), 200, cond)
        post_xy = np.asarray(p.model["body_pos"][:, b, :2]) - np.asarray(lego.POST_POS[:2])
        off = np.asarray(p.qpos0[:, t:t + 2]) - post_xy
        post_yaw = Rotation.from_quat(np.asarray(p.model["body_quat"][:, b])[:, [1, 2, 3, 0]]).as_euler("xyz")[:, 2]
        yaw = np.abs(np.asarray(p.qpos0[:, rz]) - post_yaw)
        r = np.linalg.norm(off, axis=1)
        assert r.min() >= lo - 1e-6 and r.max() <= hi + 1e-6
        assert yaw.min() >= ylo - 1e-6 and yaw.max() <= yhi + 1e-6
        if cond == "diagonal":
            np.testing.assert_allclose(np.abs(off[:, 0]), np.abs(off[:, 1]), atol=1e-6)   # on a diagonal
            assert r.min() > lego.CHAMFER + lego.POST_A                                   # beyond any lead-in


def test_straight_descent_seats_when_aligned_and_jams_from_diagonal_start():
    """Same stiff straight-down motion: aligned -> seated; diagonal start -> lands on the post, stall/jam."""
    pn = TASK.sample_physics(jax.random.PRNGKey(0), 1, "nominal")
    pd = TASK.sample_physics(jax.random.PRNGKey(0), 1, "diagonal")
    m = TASK.model()
    t, rz, b = m.jnt_qposadr[m.joint("tool_x").id], m.jnt_qposadr[m.joint("tool_rz").id], m.body("post").id
    # world 0: brick exactly over the post (no offset, post yaw matched); world 1: diagonal start
    q0 = pn.qpos0.at[0, t:t + 2].set(pn.model["body_pos"][0, b, :2] - jnp.asarray(lego.POST_POS[:2]))
    yaw0 = 2 * jnp.arctan2(pn.model["body_quat"][0, b, 3], pn.model["body_quat"][0, b, 0])
    q0 = q0.at[0, rz].set(yaw0)
    phys = jax.tree_util.tree_map(lambda a, c: jnp.concatenate([a, c]), pn.replace(qpos0=q0), pd)
    obs0 = experts.initial_obs(TASK, "nominal", phys)
    T = int(round(1.5 / TASK.control_dt))
    s = jnp.clip(jnp.arange(T) / (0.8 * T), 0, 1)
    pos = obs0.robot.tcp_pos[:, None, :] - s[None, :, None] * jnp.array([0.0, 0.0, 0.04])
    quat = jnp.broadcast_to(obs0.robot.tcp_quat[:, None, :], (2, T, 4))
    rec = experts.Recording(tcp_pos=pos, tcp_quat=quat, tcp_vel=jnp.zeros((2, T, 6)), wrench=jnp.zeros((2, T, 6)),
                            progress=jnp.zeros((2, T)), success=jnp.zeros(2, bool))
    rp = experts.Replay()
    res = experts.run(TASK, "nominal", phys, rp, state0=rp.init_state(rec), duration_s=1.5)
    assert np.asarray(res.success).tolist() == [True, False]
    e = res.log.events
    assert np.asarray(e.contact)[1].any()
    lateral = np.linalg.norm(np.asarray(jax.vmap(TASK.opening)(res.final_obs))[:, :2]
                             - np.asarray(res.final_obs.body_pos[:, 0, :2]), axis=1)
    assert lateral[1] > lego.POST_A      # the diagonal start never got around the post


def test_expert_inserts_and_do_nothing_fails():
    phys = TASK.sample_physics(jax.random.PRNGKey(1), 3)
    ctl = experts.Either(experts.get_expert(TASK), experts.Hold())
    s0 = ctl.init_state(jnp.array([True, True, False]), experts.initial_obs(TASK, "nominal", phys))
    res = experts.run(TASK, "nominal", phys, ctl, state0=s0)
    assert np.asarray(res.success).tolist() == [True, True, False]
    assert TASK.observe(jax.tree_util.tree_map(lambda x: x[0], res.final_obs)).shape == (14,)
    assert not np.asarray(res.log.events.contact)[2].any()


def _press_down(model, force_fn, seconds):
    """C-engine press: the brick starts aligned over the post; the tool's z is driven by
    ``force_fn(k, z, vz)`` [N, upward positive], its other axes held stiffly. Returns the insertion
    depth (T,) [m] and the applied downward force (T,) [N]."""
    import mujoco
    d = mujoco.MjData(model)
    joints = ("tool_x", "tool_y", "tool_z", "tool_rx", "tool_ry", "tool_rz")
    adr = [model.jnt_qposadr[model.joint(j).id] for j in joints]
    dof = [model.jnt_dofadr[model.joint(j).id] for j in joints]
    act = [model.actuator(f"{j}_motor").id for j in joints]
    mujoco.mj_forward(model, d)
    q0 = d.qpos[adr].copy()
    gains = np.array([2000.0, 2000.0, 0.0, 20.0, 20.0, 20.0])
    depth, push = [], []
    for k in range(int(seconds / model.opt.timestep)):
        u = -gains * (d.qpos[adr] - q0) - 0.05 * gains * d.qvel[dof]
        u[2] = force_fn(k, d.qpos[adr[2]] - q0[2], d.qvel[dof[2]])
        d.ctrl[act] = u
        mujoco.mj_step(model, d)
        depth.append(-(d.qpos[adr[2]] - q0[2]) - lego.START_HEIGHT)
        push.append(-u[2])
    return np.array(depth), np.array(push)


def test_press_fit_needs_10_to_20_newtons():
    """Pressed in slowly (a stiff tracker at 1 cm/s), the brick needs 10-20 N over the pads just
    before it seats, and none before the pads; a constant 3 N push, enough for a slip fit, stops
    short of the seat (descending at most 1.5 cm/s, so not by impact)."""
    m = TASK.model()
    dt = m.opt.timestep
    depth, push = _press_down(m, lambda k, z, vz: 2e4 * (-0.01 * k * dt - z) - 280.0 * vz, 3.2)
    before_pads = depth < lego.POST_H - lego.CLUTCH_Z0 - lego.CLUTCH_H
    assert depth.max() > lego.SEAT_DEPTH and push[before_pads & (depth > 0)].max() < 2.0
    at_seat = push[np.argmax(depth > lego.SEAT_DEPTH - 2e-4)]
    assert 10.0 < at_seat < 20.0, at_seat
    depth, _ = _press_down(m, lambda k, z, vz: -3.0 - 200.0 * vz, 3.0)     # at most 1.5 cm/s
    assert depth.max() < lego.SEAT_DEPTH


def test_diagonal_starts_lie_inside_the_demonstrations_support():
    """The diagonal condition is the corner of the nominal start distribution (the demonstrations'),
    not outside it."""
    assert TASK.diagonal_offset[1] <= TASK.nominal_offset * math.sqrt(2)
    assert TASK.diagonal_yaw[1] <= TASK.nominal_yaw
