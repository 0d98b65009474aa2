"""Clips (cmpjax.sim.render) and the scene positions a rollout logs for them. The rendering tests
skip where MuJoCo gets no OpenGL context (they say why)."""
import jax
import numpy as np
import pytest

from cmpjax.control import impedance
from cmpjax.sim import backends, render, rollout
from cmpjax.sim.tasks.base import FreeSpaceTask

needs_gl = pytest.mark.skipif(render.gl_unavailable() is not None, reason=str(render.gl_unavailable()))


@pytest.fixture(scope="module")
def pushed_tool():
    """The tool pushed along +x by a constant force for 0.2 s, scene positions logged."""
    task = FreeSpaceTask("tool", floor=True, max_time_s=0.2, tracked_joints=("tool_x",))
    phys = task.sample_physics(jax.random.PRNGKey(0), 2)
    phys = phys.replace(extra={"joint_torque": np.array([[3.0], [0.0]], np.float32)})
    hold = lambda es, plan, obs, w, t, k: (es, impedance.impedance_ref(es[0], es[1], 0.0, 0.0))
    be = backends.make_backend("mujoco", task)
    obs0 = be.observe(be.reset(phys))
    res = rollout.rollout(be, task, phys, lambda ps, o, k: (ps, ()), hold, key=jax.random.PRNGKey(0),
                          impedance_params=impedance.impedance_params(task.robot_info), policy_state0=np.zeros(2),
                          executor_state0=(obs0.robot.tcp_pos, obs0.robot.tcp_quat), states_batched=True,
                          log_qpos=True)
    return task, be, res


def test_logged_qpos_is_the_state_each_logged_observation_saw(pushed_tool):
    task, be, res = pushed_tool
    q, lg = np.asarray(res.log.qpos), res.log
    assert q.shape == (2, lg.tcp_pos.shape[1], be.model.nq)
    # Slide x of the tool = the tracked joint the observation logged, tick for tick (not one step late).
    np.testing.assert_array_equal(q[..., be.model.jnt_qposadr[be.model.joint("tool_x").id]], np.asarray(lg.joint_pos[..., 0]))
    assert q[0, -1, 0] > 1e-3 and abs(q[1, -1, 0]) < 1e-6          # only the pushed world moved
    no_qpos = rollout.rollout(be, task, task.sample_physics(jax.random.PRNGKey(0), 2), lambda ps, o, k: (ps, ()),
                              lambda es, plan, obs, w, t, k: (es, impedance.impedance_ref(obs.robot.tcp_pos, obs.robot.tcp_quat, 0.0, 0.0)),
                              key=jax.random.PRNGKey(0), impedance_params=impedance.impedance_params(task.robot_info),
                              duration_s=0.1)
    assert no_qpos.log.qpos is None


@needs_gl
def test_frames_show_the_scene_and_the_overlays(pushed_tool, tmp_path):
    task, be, res = pushed_tool
    q, tcp = np.asarray(res.log.qpos[0, :2]), np.asarray(res.log.tcp_pos[0, :2])
    plain = render.render_frames(be.model, q, tcp_pos=tcp, width=96, height=72)
    K = np.broadcast_to(np.diag([1500.0, 300.0, 300.0]), (2, 3, 3))
    drawn = render.render_frames(be.model, q, tcp_pos=tcp, stiffness=K, force=np.array([[20.0, 0, 0]] * 2),
                                 width=96, height=72)
    assert plain[0].shape == (72, 96, 3) and plain[0].dtype == np.uint8 and plain[0].std() > 1.0
    assert np.abs(drawn[0].astype(int) - plain[0].astype(int)).sum() > 100      # ellipsoid and arrow visible
    path = render.write_clip(be.model, str(tmp_path / "clip.gif"), 0.002, np.asarray(res.log.qpos[0, :6]),
                             every=3, width=64, height=48)
    from PIL import Image
    with Image.open(path) as im:
        assert im.n_frames == 2 and im.size == (64, 48)


def test_clip_needs_logged_positions(pushed_tool, tmp_path):
    task, be, res = pushed_tool
    with pytest.raises(ValueError, match="log_qpos"):
        render.write_clip(be.model, str(tmp_path / "x.gif"), 0.002, None)


def test_clip_picks_per_method_one_success_and_one_failure_at_the_lowest_stiffness():
    from cmpjax.methods.dq_cmp.pipeline import pick_clips
    method = np.array(["a"] * 4 + ["b"] * 4)
    k_w = np.array([50, 400, 50, 400, 50, 400, 50, 400.0])
    success = np.array([False, True, False, True, True, True, True, True])
    assert pick_clips(method, k_w, success) == [1, 0, 4]                # b never fails: no failure clip


@pytest.mark.slow
def test_mjx_scan_logs_the_same_positions():
    """The scanned (mjx) rollout logs qpos at the same point of the tick as the Python loop."""
    task = FreeSpaceTask("tool", floor=True, max_time_s=0.1, tracked_joints=("tool_x",))
    phys = task.sample_physics(jax.random.PRNGKey(0), 2).replace(
        extra={"joint_torque": np.array([[3.0], [0.0]], np.float32)})
    hold = lambda es, plan, obs, w, t, k: (es, impedance.impedance_ref(obs.robot.tcp_pos * 0 + 0.3, obs.robot.tcp_quat, 0.0, 0.0))
    be = backends.make_backend("mjx", task)
    res = rollout.rollout(be, task, phys, lambda ps, o, k: (ps, ()), hold, key=jax.random.PRNGKey(0),
                          impedance_params=impedance.impedance_params(task.robot_info), log_qpos=True)
    q = np.asarray(res.log.qpos)
    np.testing.assert_array_equal(q[..., be.model.jnt_qposadr[be.model.joint("tool_x").id]], np.asarray(res.log.joint_pos[..., 0]))
