"""Rollout: nested policy/control rates, decimated logs, replanning, no recompiles across calls."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cmpjax.control import impedance as imp
from cmpjax.sim import rollout as ro
from cmpjax.sim.backends import make_backend
from cmpjax.sim.tasks.base import FreeSpaceTask

TASK = FreeSpaceTask("tool", floor=False, policy_dt=0.02, max_time_s=0.1)


def _policy(count, obs, key):
    """Counts its calls; plans a target 1 cm further along x at every replan."""
    return count + 1, obs.robot.tcp_pos * 0 + jnp.array([0.01, 0.0, 0.3]) * (count + 1)


@chex.assert_max_traces(n=1)
def _executor(es, plan, obs, wrench, t_plan, key):
    ref = imp.impedance_ref(jnp.array([plan[0], 0.0, 0.3]), jnp.array([0.0, 1.0, 0.0, 0.0]), 400.0, 10.0)
    return jnp.maximum(es, t_plan), ref, {"t_plan": t_plan}


def test_rates_logs_and_replanning():
    be = make_backend("mujoco", TASK, n_threads=1)
    phys = TASK.sample_physics(jax.random.PRNGKey(0), 2)
    run = lambda: ro.rollout(be, TASK, phys, _policy, _executor, key=jax.random.PRNGKey(0),
                             impedance_params=imp.impedance_params(TASK.robot_info),
                             policy_state0=jnp.asarray(0), executor_state0=jnp.asarray(0.0), log_every=2)
    res = run()
    # 0.1 s / 0.02 s = 5 policy calls; 10 ticks per plan, logged every 2nd tick -> T = 25.
    np.testing.assert_array_equal(res.policy_state, [5, 5])
    assert res.log.tcp_pos.shape == (2, 25, 3) and res.log.ref.K_pos.shape == (2, 25, 3, 3)
    np.testing.assert_allclose(res.log.time[0], 0.004 * np.arange(25), atol=1e-6)
    # t_plan restarts at each replan: 0, 0.004, ..., 0.016, 0, ...
    np.testing.assert_allclose(res.log.aux["t_plan"][0], np.tile(0.004 * np.arange(5), 5), atol=1e-6)
    np.testing.assert_allclose(res.executor_state, 0.018, atol=1e-6)
    # The reference steps by 1 cm at each replan, and the TCP follows in +x.
    np.testing.assert_allclose(res.log.ref.pos[0, ::5, 0], 0.01 * np.arange(1, 6), atol=1e-6)
    assert float(res.final_obs.robot.tcp_pos[0, 0]) > 0.01
    assert res.log.policy_obs.shape == (2, 25, 19) and not res.success.any()
    run()   # a second call with the same functions reuses the compiled tick (max_traces=1)


def test_bad_rates_rejected():
    be = make_backend("mujoco", TASK, n_threads=1)
    phys = TASK.sample_physics(jax.random.PRNGKey(0), 1)
    with pytest.raises(ValueError, match="log_every"):
        ro.rollout(be, TASK, phys, _policy, _executor, key=jax.random.PRNGKey(0),
                   impedance_params=imp.impedance_params(TASK.robot_info), log_every=3)
    with pytest.raises(ValueError, match="JAX backend"):
        ro.rollout(be, TASK, phys, _policy, _executor, key=jax.random.PRNGKey(0),
                   impedance_params=imp.impedance_params(TASK.robot_info), scan=True)


@pytest.mark.slow
def test_scan_path_matches_python_path_on_mjx():
    be = make_backend("mjx", TASK)
    phys = TASK.sample_physics(jax.random.PRNGKey(0), 2)
    kw = dict(key=jax.random.PRNGKey(0), impedance_params=imp.impedance_params(TASK.robot_info),
              policy_state0=jnp.asarray(0), executor_state0=jnp.asarray(0.0), log_every=2, duration_s=0.04)
    a = ro.rollout(be, TASK, phys, _policy, _executor.__wrapped__, scan=True, **kw)
    b = ro.rollout(be, TASK, phys, _policy, _executor.__wrapped__, scan=False, **kw)
    np.testing.assert_allclose(a.log.tcp_pos, b.log.tcp_pos, atol=1e-6)
    np.testing.assert_array_equal(a.policy_state, b.policy_state)


@chex.assert_max_traces(n=1)
def _bound_policy(step, count, obs, key):
    """Plans a target ``step`` m further along x at every replan (``step``: a ParamFn's params)."""
    return count + 1, obs.robot.tcp_pos * 0 + jnp.array([1.0, 0.0, 0.0]) * step * (count + 1) + jnp.array([0, 0, 0.3])


def test_param_fn_weights_are_arguments_not_constants():
    """Rollouts of one ParamFn with other params compile once (max_traces=1 on the policy and the
    executor) and still use each call's params: the reference steps by each call's own increment."""
    be = make_backend("mujoco", TASK, n_threads=1)
    phys = TASK.sample_physics(jax.random.PRNGKey(0), 2)
    executor = chex.assert_max_traces(n=1)(_executor.__wrapped__)
    refs = []
    for step in (0.01, 0.02):
        res = ro.rollout(be, TASK, phys, ro.ParamFn(_bound_policy, jnp.asarray(step)), executor,
                         key=jax.random.PRNGKey(0), impedance_params=imp.impedance_params(TASK.robot_info),
                         policy_state0=jnp.asarray(0), executor_state0=jnp.asarray(0.0), log_every=2)
        refs.append(np.asarray(res.log.ref.pos[0, ::5, 0]))
    np.testing.assert_allclose(refs[0], 0.01 * np.arange(1, 6), atol=1e-6)
    np.testing.assert_allclose(refs[1], 0.02 * np.arange(1, 6), atol=1e-6)
