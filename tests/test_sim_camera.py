"""The camera model (cmpjax.sim.camera): noise statistics against their closed forms, the frame
schedule and latency against a hand-counted sequence, and in a closed-loop rollout: policies and
executors see the camera (a privileged executor the truth), the logged observation is what the
policy saw, the robot state and the physics are untouched."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cmpjax.control import impedance as imp
from cmpjax.geometry import quaternion as quat
from cmpjax.sim import camera as cam
from cmpjax.sim import experts
from cmpjax.sim import rollout as ro
from cmpjax.sim.backends import make_backend
from cmpjax.sim.tasks import get_task


def _obs(task, n=1):
    o = experts.initial_obs(task, "nominal", task.sample_physics(jax.random.PRNGKey(0), n))
    return jax.tree_util.tree_map(lambda x: x[0], o)


@pytest.fixture(scope="module")
def mcb_obs():
    return _obs(get_task("mcb"))


def test_params_from_physical_units_and_bad_input():
    p = cam.camera_params(control_dt=0.001, rate_hz=30.0, latency_s=0.067)
    assert (p.period, p.delay) == (33, 2)        # round(1000 / 30) ticks; round(0.067 / 0.033) frames
    p = cam.camera_params(control_dt=0.002, rate_hz=10.0, latency_s=0.0)
    assert (p.period, p.delay) == (50, 0)
    with pytest.raises(ValueError, match="rate_hz"):
        cam.camera_params(control_dt=0.001, rate_hz=0.0)
    with pytest.raises(ValueError, match="pos_std"):
        cam.camera_params(control_dt=0.001, pos_std=-1e-3)


def test_noise_statistics_match_the_closed_forms(mcb_obs):
    """Over 4000 episodes of a still scene: reading - truth has std sqrt(bias^2 + noise^2) per axis
    across episodes, and std = noise within an episode (the offset is constant); orientations alike
    in the rotation vector Log(q_read q_true^-1)."""
    p = cam.camera_params(control_dt=0.001, rate_hz=100.0, latency_s=0.0, pos_std=0.002, rot_std=0.02,
                          joint_std=0.01, bias_pos_std=0.003, bias_rot_std=0.03, bias_joint_std=0.02)
    E, F = 4000, 6                      # episodes, frames (period 10 ticks)

    def episode(key):
        k0, k1 = jax.random.split(key)
        s = cam.init(p, mcb_obs, k0)

        def tick(s, k):
            s = cam.step(p, s, mcb_obs, k)
            return s, cam.view(s, mcb_obs)
        _, seen = jax.lax.scan(tick, s, jax.random.split(k1, F * p.period))
        return seen
    seen = jax.jit(jax.vmap(episode))(jax.random.split(jax.random.PRNGKey(3), E))
    frames = slice(p.period - 1, None, p.period)       # one tick per frame
    dp = np.asarray(seen.body_pos[:, frames] - mcb_obs.body_pos)                 # (E, F, nb, 3)
    dr = np.asarray(quat.log(quat.multiply(seen.body_quat[:, frames], quat.conjugate(mcb_obs.body_quat))))
    dj = np.asarray(seen.joint_pos[:, frames] - mcb_obs.joint_pos)
    for d, noise, bias in ((dp, 0.002, 0.003), (dr, 0.02, 0.03), (dj, 0.01, 0.02)):
        np.testing.assert_allclose(d.std(axis=(0, 1)), np.hypot(noise, bias), rtol=0.05)
        np.testing.assert_allclose(np.sqrt(d.var(axis=1, ddof=1).mean(0)), noise, rtol=0.05)
        assert np.abs(d.mean(axis=(0, 1))).max() < 4 * np.hypot(noise, bias) / np.sqrt(E)


def test_frames_are_held_and_delayed(mcb_obs):
    """A lever angle that grows by 1 per tick, no noise: at tick i the reading is the frame taken
    ``delay`` frames earlier, held between frames (frame k > 0 from the tick before k * period)."""
    p = cam.camera_params(control_dt=0.001, rate_hz=200.0, latency_s=0.010, pos_std=0, rot_std=0, joint_std=0,
                          bias_pos_std=0, bias_rot_std=0, bias_joint_std=0)
    assert (p.period, p.delay) == (5, 2)
    at = lambda i: mcb_obs.replace(joint_pos=mcb_obs.joint_pos * 0 + float(i))
    s = cam.init(p, at(0), jax.random.PRNGKey(0))
    got = []
    for i in range(40):
        got.append(float(cam.view(s, at(i)).joint_pos[0]))
        s = cam.step(p, s, at(i), jax.random.PRNGKey(i))
    want = []
    for i in range(40):
        k = i // p.period - p.delay                    # the frame read at tick i
        want.append(0.0 if k <= 0 else float(k * p.period - 1))
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(np.asarray(cam.view(s, at(0)).robot.tcp_pos), np.asarray(mcb_obs.robot.tcp_pos))


def _seen_executor(es, plan, obs, wrench, t_plan, key):
    """Holds the TCP where it starts; reports the object position it is shown."""
    ref = imp.impedance_ref(es[:3], es[3:], 800.0, 30.0)
    return es, ref, {"seen_pos": obs.body_pos[0]}


def test_rollout_policies_see_the_camera_and_the_physics_is_unchanged():
    task = get_task("boxflip")
    be = make_backend("mujoco", task, n_threads=1)
    phys = task.sample_physics(jax.random.PRNGKey(1), 2)
    o0 = be.observe(be.reset(phys))
    es0 = jnp.concatenate([o0.robot.tcp_pos, o0.robot.tcp_quat], -1)

    def policy(count, obs, key):
        return count + 1, obs.body_pos[0]
    camera = cam.camera_params(control_dt=task.control_dt, pos_std=0.002, bias_pos_std=0.003)
    run = lambda c, privileged=False: ro.rollout(
        be, task, phys, policy, _seen_executor, key=jax.random.PRNGKey(0),
        impedance_params=imp.impedance_params(task.robot_info), policy_state0=jnp.zeros((2,), jnp.int32),
        executor_state0=es0, states_batched=True, duration_s=0.3, camera=c, privileged_executor=privileged)
    exact, seen, demo = run(None), run(camera), run(camera, True)
    # a privileged executor (the scripted demonstrator) sees the truth; the log keeps the camera's view
    np.testing.assert_array_equal(demo.log.aux["seen_pos"], demo.log.body_pos[:, :, 0])
    np.testing.assert_array_equal(demo.log.policy_obs, seen.log.policy_obs)
    np.testing.assert_array_equal(exact.log.aux["seen_pos"], exact.log.body_pos[:, :, 0])
    np.testing.assert_array_equal(seen.log.tcp_pos, exact.log.tcp_pos)      # the camera changes no physics
    np.testing.assert_array_equal(seen.log.body_pos, exact.log.body_pos)
    d = np.asarray(seen.log.aux["seen_pos"] - seen.log.body_pos[:, :, 0])
    assert 1e-4 < np.abs(d).mean() < 0.02
    obs_log = np.asarray(seen.log.policy_obs)
    np.testing.assert_array_equal(obs_log[..., 7:10], seen.log.aux["seen_pos"])   # logged = what was seen
    np.testing.assert_array_equal(obs_log[..., :3], seen.log.tcp_pos)             # proprioception exact
    # sample-and-hold: the seen position changes only where a camera frame arrives
    changes = np.flatnonzero(np.any(np.diff(np.asarray(seen.log.aux["seen_pos"][0]), axis=0) != 0, axis=-1)) + 1
    assert len(changes) and np.all(changes % camera.period == 0)
