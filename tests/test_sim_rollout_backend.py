"""The mujoco backend's ``parallel="rollout"`` mode (``mujoco.rollout`` substeps + observation pass):
the same results as the thread pool within the mujoco-vs-mjx parity tolerances (in practice equal
in float32), per-world masses, a diverging world flagged and frozen, a world that MuJoCo itself
resets after an instability flagged, and the other modes untouched."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cmpjax.geometry import quaternion
from cmpjax.sim.backends import make_backend
from cmpjax.sim.types import REASON_DIVERGED, REASON_NAN

from test_sim_backends import TASK, _flatten, _scripted


@pytest.fixture(scope="module")
def thread_result():
    return _scripted(make_backend("mujoco", TASK, n_threads=2))


@pytest.mark.parametrize("n_threads", [1, 2])
def test_rollout_mode_matches_threads(thread_result, n_threads):
    be = make_backend("mujoco", TASK, n_threads=n_threads, parallel="rollout")
    assert be.parallel == "rollout"
    try:
        res = _scripted(be)
    finally:
        be.close()
    ref = thread_result
    np.testing.assert_array_equal(res.failed, ref.failed)
    np.testing.assert_array_equal(res.reason, ref.reason)
    assert int(res.reason[2]) == REASON_DIVERGED
    np.testing.assert_allclose(res.final_obs.time[:2], 0.2, atol=1e-9)
    assert float(res.final_obs.time[2]) < 0.01                  # the diverged world stays frozen
    # the tolerances of test_backend_parity_mujoco_vs_mjx ...
    np.testing.assert_allclose(res.log.tcp_pos[:2], ref.log.tcp_pos[:2], atol=5e-4)
    assert float(jnp.max(quaternion.distance(res.log.tcp_quat[:2], ref.log.tcp_quat[:2]))) < 5e-3
    np.testing.assert_allclose(res.log.contact_force[:2, -5:], ref.log.contact_force[:2, -5:], rtol=0.05, atol=0.2)
    np.testing.assert_allclose(res.log.wrench[:2, -5:, 2], ref.log.wrench[:2, -5:, 2], rtol=0.05, atol=0.2)
    # ... and much tighter: only the solver warm start differs, below float32 resolution here
    for a, b in zip(_flatten(res.log), _flatten(ref.log)):
        if np.issubdtype(a.dtype, np.floating):
            np.testing.assert_allclose(a[:2], b[:2], rtol=1e-5, atol=1e-5)
        else:
            np.testing.assert_array_equal(a, b)
    assert np.all(res.log.contact_force[:2, -1, 0] > 1.0)
    assert np.abs(res.log.tcp_pos[0, 4] - res.log.tcp_pos[1, 4]).max() > 1e-4   # per-world masses


@pytest.mark.parametrize("parallel", ["thread", "rollout"])
def test_world_reset_by_mujoco_is_flagged(parallel):
    """A 1e15 N push on world 1's tracked joint from the second tick: |qacc| > mjMAXVAL, so
    MuJoCo's own check resets that world (its time back to 0) inside the step; it must be flagged,
    not carried on from the reset state. A world that starts too fast is flagged at reset, NaN commands fail their world."""
    be = make_backend("mujoco", TASK, n_threads=2, parallel=parallel)
    try:
        phys = TASK.sample_physics(jax.random.PRNGKey(0), 4)
        phys = phys.replace(qvel0=phys.qvel0.at[3, 0].set(1e4))
        w = be.reset(phys)
        np.testing.assert_array_equal(be.status(w).failed, [False, False, False, True])
        assert int(be.status(w).reason[3]) == REASON_DIVERGED
        ctrl = np.zeros((4, len(be.index.arm_act)))
        push = np.zeros((4, 3))
        push[1, 0] = 1e15
        be.step_control(w, ctrl)     # (a reset in the very first substep, at time 0, would not show)
        for _ in range(2):
            be.step_control(w, ctrl, joint_torque=push)
        st = be.status(w)
        np.testing.assert_array_equal(st.failed, [False, True, False, True])
        assert int(st.reason[1]) == REASON_NAN
        t = np.asarray(be.observe(w).time)
        np.testing.assert_allclose(t[[0, 2]], 3 * TASK.control_dt, atol=1e-9)
        np.testing.assert_allclose(t[1], TASK.control_dt, atol=1e-9)   # frozen at its last good state
        assert t[3] == 0.0
        assert np.all(np.isfinite(np.asarray(be.observe(w).robot.tcp_pos)))
        bad = ctrl.copy()
        bad[2, 0] = np.nan
        be.step_control(w, bad)
        np.testing.assert_array_equal(be.status(w).failed, [False, True, True, True])
        np.testing.assert_allclose(float(be.observe(w).time[0]), 4 * TASK.control_dt, atol=1e-9)
    finally:
        be.close()


def test_rollout_mode_nan_at_reset_and_new_resets():
    be = make_backend("mujoco", TASK, n_threads=1, parallel="rollout")
    try:
        phys = TASK.sample_physics(jax.random.PRNGKey(0), 2)
        w = be.reset(phys.replace(qpos0=phys.qpos0.at[1, 0].set(jnp.nan)))
        np.testing.assert_array_equal(be.status(w).failed, [False, True])
        be.step_control(w, np.zeros((2, 6)))
        w2 = be.reset(phys)            # a second reset, other batch size paths: all live again
        be.step_control(w2, np.zeros((2, 6)))
        np.testing.assert_allclose(np.asarray(be.observe(w2).time), TASK.control_dt, atol=1e-9)
        np.testing.assert_allclose(np.asarray(be.observe(w).time), [TASK.control_dt, 0.0], atol=1e-9)
    finally:
        be.close()
    with pytest.raises(RuntimeError, match="closed"):
        be.step_control(w2, np.zeros((2, 6)))
