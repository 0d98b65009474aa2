"""GIPD task observations: pose-only features (no twists, no wrench), in the documented order."""
import jax
import numpy as np
import pytest

from cmpjax.sim import experts
from cmpjax.sim.tasks import get_task

# expected features, independent of the task code: (name, SimObs getter)
POSES = {
    "boxflip": lambda o: [o.robot.tcp_pos, o.robot.tcp_quat, o.body_pos[0], o.body_quat[0]],
    "mcb": lambda o: [o.robot.tcp_pos, o.robot.tcp_quat, o.body_pos[0], o.joint_pos[:1]],
    "lego": lambda o: [o.robot.tcp_pos, o.robot.tcp_quat, o.body_pos[0], o.body_quat[0]],
}


@pytest.mark.parametrize("name", sorted(POSES))
def test_observation_is_the_poses_and_ignores_velocities(name):
    task = get_task(name)
    obs = experts.initial_obs(task, "nominal", task.sample_physics(jax.random.PRNGKey(0), 1))
    o = jax.tree_util.tree_map(lambda x: x[0], obs)
    want = np.concatenate([np.asarray(x) for x in POSES[name](o)])
    got = np.asarray(task.observe(o))
    np.testing.assert_array_equal(got, want)
    rng = np.random.default_rng(0)
    moving = o.replace(robot=o.robot.replace(tcp_vel=rng.normal(size=6).astype(np.float32)),
                       body_vel=rng.normal(size=o.body_vel.shape).astype(np.float32),
                       joint_vel=rng.normal(size=o.joint_vel.shape).astype(np.float32),
                       contact_force=o.contact_force + 5.0)
    np.testing.assert_array_equal(np.asarray(task.observe(moving)), got)
