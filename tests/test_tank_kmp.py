"""The energy-tank method (cmpjax.methods.tank_kmp) in one file, so one pytest-xdist worker compiles
its held-pose rollouts (the executor test and the tiny run share programs; two workers writing one
compilation-cache entry at once crashed one of them).

Algorithm 1 on a held pose in closed loop on the FR3, pushed by the simulated operator along y with
40 N at the wrist: the tanks stay in [0, E_max], only the pushed DoF's tank fills, softens (eq. 16)
and triggers, its via-point moves only that coordinate of the held pose to where the person left
it, and after the push a high-variance DoF (fast dissipation, eq. 15) regains its stiffness within
seconds while a low-variance one stays compliant. (With the paper's K_P = 1000 N/m and E* = 0.5 J a
push must exceed about sqrt(2 K_P E*) = 32 N to fill a translational tank past E*: the work a held
spring takes is F^2 / (2 K_P).) Then the threshold baseline per DoF, and
experiments/tank_kmp_fixed_pose.py end to end on a tiny configuration (every method's stage, its
saved timelines and the report, the detection scores against the saved ground truth) and its
config errors."""

import json
import runpy
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cmpjax.control import energy_tank, impedance
from cmpjax.harness import config as hconfig
from cmpjax.harness import presets
from cmpjax.io.runs import load_npz
from cmpjax.methods.tank_kmp import execution as ex
from cmpjax.methods.tank_kmp.config import TankFixedPoseConfig
from cmpjax.sim import operator, rollout
from cmpjax.sim.backends import make_backend
from cmpjax.sim.tasks.fixed_pose import FixedPose
from conftest import tiny_run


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


ROOT = Path(__file__).resolve().parents[1]
TINY = ["eval.operators=2", "eval.validation_operators=2", "eval.directions=[y]", "episode_s=3.0", "operator.t_start=[0.3,0.5]",
        "operator.force=[50,55]", "operator.distance=[0.05,0.06]", "operator.links=[7]", "n_threads=1"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    exp = runpy.run_path(str(ROOT / "experiments" / "tank_kmp_fixed_pose.py"))["EXPERIMENT"]
    return tiny_run(tmp_path_factory, exp, TINY)


def test_every_method_runs_and_the_report_matches_the_saved_timelines(run_dir):
    m = json.loads((run_dir / "metrics.json").read_text())
    assert set(m["eval"]) == {"tank_kmp", "tank_fixed_pd", "force_threshold"}
    # The threshold was tuned on the validation pushes along y: below them on y, above all else seen elsewhere.
    F_th = np.asarray(m["threshold"]["F_th"])
    assert 0 < F_th[1] < 50.0 and (run_dir / "data" / "threshold.npz").is_file()
    for name in ("tables.md", "fig3_y.png", "data/eval_tank_kmp.npz"):
        assert (run_dir / name).is_file(), name
    for method, r in m["eval"].items():
        d = load_npz(run_dir / "data" / f"eval_{method}.npz")
        c = r["directions"]["y"]
        assert c["n"] == 2 and d["trigger"].shape == d["intent"].shape == (2, 300, 6)
        assert d["intent"][:, :, 1].any(axis=1).all() and not d["intent"][:, :, [0, 2, 3, 4, 5]].any()
        meant_y = d["intent"][:, :, 1]
        answered = (d["trigger"][:, :, 1] & meant_y).any(axis=1)
        assert c["detected"] == int(answered.sum())                       # within the grace window, at least these
        assert c["detected"] == 2, method                                 # 50 N at the wrist: every method notices
    # The threshold reacts at once; the tanks need energy (a few hundred ms).
    lat = {k: r["directions"]["y"]["latency_s"]["mean"] for k, r in m["eval"].items()}
    assert lat["force_threshold"] < 0.15 < lat["tank_kmp"]
    md = (run_dir / "tables.md").read_text()
    assert "Correction along y" in md and "2/2 [" in md


def test_config_errors_are_named():
    base = presets.path("tank_kmp", "default")
    with pytest.raises(hconfig.ConfigError, match="not an energy-tank-experiment method"):
        hconfig.parse(TankFixedPoseConfig, base, ["eval.methods=[gipd]"])
    with pytest.raises(hconfig.ConfigError, match="eval.directions entry 'w'"):
        hconfig.parse(TankFixedPoseConfig, base, ["eval.directions=[w]"])
    with pytest.raises(hconfig.ConfigError, match="needs 6 values"):
        hconfig.parse(TankFixedPoseConfig, base, ["tank.K_P=[1000,1000]"])
    with pytest.raises(hconfig.ConfigError, match="operator.force"):
        hconfig.parse(TankFixedPoseConfig, base, ["operator.force=[60,30]"])
