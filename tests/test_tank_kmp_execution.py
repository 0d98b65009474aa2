"""Algorithm 1 on a held pose (cmpjax.methods.tank_kmp.execution) in closed loop on the FR3, pushed
by the simulated operator along y with 40 N at the wrist: the tanks stay in [0, E_max], only the
pushed DoF's tank fills, softens (eq. 16) and triggers, its via-point moves only that coordinate
of the held pose to where the person left it, and after the push a high-variance DoF (fast
dissipation, eq. 15) regains its stiffness within seconds while a low-variance one stays compliant.

(With the paper's K_P = 1000 N/m and E* = 0.5 J a push must exceed about sqrt(2 K_P E*) = 32 N
to fill a translational tank past E*: the work a held spring takes is F^2 / (2 K_P).)"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cmpjax.control import energy_tank, impedance
from cmpjax.methods.tank_kmp import execution as ex
from cmpjax.sim import operator, rollout
from cmpjax.sim.backends import make_backend
from cmpjax.sim.tasks.fixed_pose import FixedPose


def test_held_pose_yields_to_a_push_on_its_dof_only_and_recovers_by_its_variance():
    task = FixedPose(max_time_s=6.0)
    B = 2
    ops = operator.sample_operators(jax.random.PRNGKey(1), B, [0.0, 1.0, 0.0], force=(40.0, 40.0), distance=(0.06, 0.06),
                                    t_start=(0.3, 0.3), ramp_s=(0.3, 0.3), tremor=(0.03, 0.03), links=(7,))
    be = make_backend("mujoco", task, n_threads=1)
    phys = task.sample_physics(jax.random.PRNGKey(0), B)
    obs0 = be.observe(be.reset(phys))
    tanks = energy_tank.make_params(6, dt=task.control_dt)        # Sec. V-A: E_max 1, E* 0.5, P_d in [0.01, 0.5]
    # World 0: the demonstrations disagree on y (sigma2 = 1: fast dissipation); world 1: they agree (0.01).
    sigma2 = jnp.array([[0.1, 1.0, 0.001, 0.01, 0.01, 0.01], [0.1, 0.01, 0.001, 0.01, 0.01, 0.01]])
    es0 = ex.init_hold(obs0.robot.tcp_pos, obs0.robot.tcp_quat, sigma2)
    ip = impedance.impedance_params(task.robot_info, control_dt=task.control_dt)
    res = rollout.rollout(be, task, phys, lambda ps, o, k: (ps, ()), rollout.ParamFn(ex.hold_step, tanks),
                          key=jax.random.PRNGKey(0), impedance_params=ip, executor_state0=es0, states_batched=True,
                          event_state0=task.operator_event_state(ops, obs0), log_every=5)
    aux, t = res.log.aux, np.asarray(res.log.time[0])
    E, K, trig = np.asarray(aux["E"]), np.asarray(aux["K"]), np.asarray(aux["trigger"])
    assert (E >= 0).all() and (E <= np.asarray(tanks.E_max) + 1e-6).all()
    assert trig[:, :, 1].any(axis=1).all()                          # the pushed DoF triggered in both worlds
    assert not trig[:, :, [0, 2, 3, 4, 5]].any()                    # and no other DoF did
    K_P = np.asarray(tanks.K_P)
    assert (K[:, :, 1].min(1) < 0.2 * K_P[1]).all()                 # it softened (eq. 16) ...
    np.testing.assert_allclose(K[:, :, [0, 2, 3, 4, 5]], np.broadcast_to(K_P[[0, 2, 3, 4, 5]], K[:, :, :5].shape),
                               rtol=1e-5)                           # ... while the others stayed stiff
    # The via-point kept the correction in y only: the final held pose and where the TCP rests.
    xi0, xi1 = np.asarray(es0.xi), np.asarray(res.executor_state.xi)
    moved = xi1 - xi0
    assert (moved[:, 1] > 0.03).all()
    np.testing.assert_allclose(moved[:, [0, 2, 3, 4, 5]], 0.0, atol=1e-7)
    np.testing.assert_allclose(np.asarray(res.final_obs.robot.tcp_pos[:, 1]), xi1[:, 1], atol=5e-3)
    # Stiffness regained (K_y back above 90% of K_P) after the last trigger: sooner where sigma2 is high.
    def regained(w):
        last = np.nonzero(trig[w, :, 1])[0].max()
        back = np.nonzero((K[w, :, 1] > 0.9 * K_P[1]) & (np.arange(len(t)) > last))[0]
        return t[back[0]] if back.size else np.inf
    assert regained(0) < regained(1)
    assert np.isfinite(regained(0))


def test_threshold_baseline_triggers_per_dof_and_holds_on_bad_data():
    from types import SimpleNamespace
    p = ex.threshold_params(F_th=(10.0, 10.0, 10.0, 3.0, 3.0, 3.0))
    pos, quat = jnp.array([0.3, 0.0, 0.5]), jnp.array([0.0, 1.0, 0.0, 0.0])
    es = ex.init_hold(pos, quat, jnp.full(6, 0.01))
    obs = SimpleNamespace(robot=SimpleNamespace(tcp_pos=pos + jnp.array([0.02, 0.01, 0.0]), tcp_quat=quat))
    _, ref, aux = ex.threshold_step(p, es, (), obs, jnp.array([12.0, 5.0, 0.0, 0.0, 0.0, -4.0]), 0.0, None)
    np.testing.assert_array_equal(aux["trigger"], [True, False, False, False, False, True])
    np.testing.assert_allclose(aux["K"], [100.0, 1000.0, 1000.0, 100.0, 100.0, 10.0])
    np.testing.assert_allclose(ref.pos, [0.32, 0.0, 0.5], atol=1e-7)         # the x via-point only
    _, ref, aux = ex.threshold_step(p, es, (), obs, jnp.full(6, jnp.nan), 0.0, None)
    assert not np.asarray(aux["trigger"]).any() and np.allclose(aux["K"], p.K_P)
    with pytest.raises(ValueError, match="F_th > 0"):
        ex.threshold_params(F_th=0.0)
