"""The energy-tank bearing-ring experiment (experiments/tank_kmp_ring.py, Energy tanks Sec. V-B) on
a tiny configuration, one run shared by the checks: every demonstration succeeds (the demos stage
refuses to go on otherwise) while the learned skill, replayed without anyone in the changed world,
does not (the obstacle is in its way); the grasp transmits the ring's weight to the arm's sensed
wrench; a DoF's via-points touch only that DoF of the skill; the saved scores agree with the saved
timelines; resume reuses every stage; the tour notebook runs. Then the building blocks on their own:
the operator's guiding push, via-point insertion, threshold tuning, config errors."""
import json
import runpy

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cmpjax.eval import detection
from cmpjax.harness import config as hconfig
from cmpjax.harness import presets
from cmpjax.io.runs import load_npz
from cmpjax.methods.tank_kmp import execution as ex
from cmpjax.methods.tank_kmp.config import TankRingConfig
from cmpjax.sim import operator
from cmpjax.sim.tasks import bearing_ring as br
from conftest import tiny_run

TINY = ["eval.operators=3", "eval.validation_operators=2", "eval.methods=[tank_kmp,no_correction]", "n_threads=1"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    exp = runpy.run_path("experiments/tank_kmp_ring.py")["EXPERIMENT"]
    return tiny_run(tmp_path_factory, exp, TINY)


def test_outputs_and_the_learned_skill_fails_in_the_changed_world(run_dir):
    for name in ("config.yaml", "stages.json", "metrics.json", "tables.md", "fig5_tank_kmp.png", "fig5_no_correction.png",
                 "data/demos.npz", "data/skill.npz", "data/threshold.npz"):
        assert (run_dir / name).is_file(), name
    m = json.loads((run_dir / "metrics.json").read_text())
    assert m["demos"]["succeeded"] == 3
    assert m["skill"]["mean_error_mm"] < 25.0       # the GMR mean follows the demonstrations ...
    d, sk = load_npz(run_dir / "data" / "demos.npz"), load_npz(run_dir / "data" / "skill.npz")
    t_close = float(sk["grip"][0])                  # ... closely where the task is precise: the grasp
    at = lambda t, x: np.interp(t_close, t, x)
    grasp_err = [abs(at(sk["s"] * float(sk["duration"]), sk["mu"][:, j]) - at(d["t"][0], d["xi"][:, :, j].mean(0))) for j in range(3)]
    assert max(grasp_err) < 0.004
    plain = load_npz(run_dir / "data" / "eval_no_correction.npz")
    assert not plain["replay_success"].any() and set(plain["replay_outcome"]) <= {"touched_obstacle", "not_on_peg"}
    assert not plain["trigger"].any() and (plain["K"] == np.asarray(TankRingConfig().tank.K_P)).all()
    assert "| Tanks (uncertainty-aware P_d) |" in (run_dir / "tables.md").read_text()


def test_the_grasp_carries_the_ring_weight_on_the_sensed_wrench(run_dir):
    """Between the lift and the station push the robot carries the ring and nobody touches it: the
    sensed force is its weight (0.25 kg: -2.45 N along z), within its accelerations."""
    d = [load_npz(run_dir / "data" / f"eval_{m}.npz") for m in ("tank_kmp", "no_correction")]
    s = (d[0]["t"] > 5.0) & (d[0]["t"] < 6.2)
    w = np.concatenate([x["wrench"][:, s].mean(1) for x in d])         # (worlds, 6)
    carried = np.concatenate([x["outcome"] != "missed_grasp" for x in d]) & (w[:, 2] < -1.0)
    assert carried.sum() >= 2
    np.testing.assert_allclose(w[carried, 2], -br.RING_MASS * 9.81, rtol=0.25)
    assert np.abs(w[carried, :2]).max() < 0.5


def test_scores_agree_with_the_saved_timelines(run_dir):
    d = load_npz(run_dir / "data" / "eval_tank_kmp.npz")
    sk = load_npz(run_dir / "data" / "skill.npz")
    assert ((d["E"] >= 0) & (d["E"] <= np.asarray(TankRingConfig().tank.E_max) + 1e-6)).all()
    # A via-point only where its DoF's tank triggered, and the corrected means moved only there.
    fired = d["trigger"].any(1)                                    # (B, 6)
    moved = np.abs(d["mu"] - sk["mu"][None, :, :6]).max(1) > 1e-6  # (B, 6)
    assert (d["via"].any(1) == fired).all() and not (moved & ~fired).any()
    detected = d["trigger"][..., 2].any(1) & d["intent"][..., 2].any(1)
    assert (d["detected_z"] <= detected).all()
    m = json.loads((run_dir / "metrics.json").read_text())["eval"]["tank_kmp"]
    assert m["success"] == int(d["success"].sum()) and m["replay_success"] == int(d["replay_success"].sum())


def test_resume_reuses_every_stage(run_dir, capsys):
    from cmpjax.harness import cli
    exp = runpy.run_path("experiments/tank_kmp_ring.py")["EXPERIMENT"]
    cli.main(exp, ["--out", str(run_dir.parents[1]), "--resume", str(run_dir)])
    out = capsys.readouterr().out
    assert out.count("done earlier, reusing its outputs") == 5 and "[tank_kmp: corrected runs]" not in out


def test_tour_notebook_runs(run_dir, run_tour):
    text = run_tour("tank_kmp_tour", run_dir)
    assert "local KMP = full KMP:" in text and "tanks within [0, E_max]: True" in text


def test_via_point_changes_only_its_dof():
    n = 10
    skill_state = ex.SkillState(tank=None, s=jnp.tile(jnp.linspace(0, 1, n)[:, None], (1, 6)), mu=jnp.zeros((n, 6)),
                                var=jnp.ones((n, 6)), via=jnp.zeros((n, 6), bool), quat0=jnp.array([1.0, 0, 0, 0]))
    p = ex.SkillParams(tank=None, kmp=None, kmp_var=None, duration=jnp.asarray(10.0), gamma=jnp.asarray(1e-5),
                       F_th=None, K_P=None, K_min=None)
    trig = jnp.array([False, False, True, False, False, False])
    out = ex.with_via_points(p, skill_state, trig, jnp.arange(1.0, 7.0), jnp.asarray(0.52))
    changed = np.argwhere(np.asarray(out.mu != skill_state.mu))
    assert changed.tolist() == [[5, 2]] and float(out.mu[5, 2]) == 3.0
    assert float(out.var[5, 2]) == pytest.approx(1e-5) and float(out.s[5, 2]) == pytest.approx(0.52)
    assert np.asarray(out.via).sum() == 1 and (np.asarray(out.s[:, [0, 1, 3, 4, 5]]) == np.asarray(skill_state.s[:, [0, 1, 3, 4, 5]])).all()


def test_guide_push_leads_to_its_level_and_lets_go():
    plan = operator.PushPlan(direction=(0.0, 0.0, 1.0), level_from=(0.2, 0.2), level=(0.3, 0.3), t_start=(1.0, 1.0),
                             t_end=(3.0, 3.0), lead_s=(1.0, 1.0), force=(40.0, 40.0), ramp_s=(0.2, 0.2), links=(6,))
    g = jax.tree_util.tree_map(lambda x: x[0], operator.sample_guides(jax.random.PRNGKey(0), 1, (plan,)))
    step = jax.jit(operator.guide_step)
    f = lambda t, z: np.asarray(step(g, jnp.asarray(t), jnp.array([0.4, 0.0, z]))[0])[0]
    assert (f(0.9, 0.1) == 0).all()                        # before the push
    assert f(1.5, 0.1)[2] == pytest.approx(40.0, rel=0.1)  # leaning in, far short of the aim
    assert f(1.5, 0.25)[2] == pytest.approx(0.0, abs=1e-6)  # at 1.5 s the aim is 0.25 m: reached, no push
    assert f(2.5, 0.29)[2] == pytest.approx(40 * 0.5, rel=0.1)   # easing off 1 cm short of 0.3 m
    assert f(3.3, 0.1)[2] == 0 and f(2.5, 0.1)[:2].tolist() == [0.0, 0.0]
    intent = lambda t: np.asarray(step(g, jnp.asarray(t), jnp.zeros(3))[1])
    assert intent(2.0).tolist() == [False, False, True, False, False, False] and not intent(3.5).any()
    with pytest.raises(ValueError, match="direction must be a non-zero"):
        operator.sample_guides(jax.random.PRNGKey(0), 1, (operator.PushPlan((0, 0, 0), (0, 0), (0, 1), (0, 1), (1, 2)),))
    with pytest.raises(ValueError, match="t_end range must have lo <= hi"):
        operator.sample_guides(jax.random.PRNGKey(0), 1, (operator.PushPlan((0, 0, 1), (0, 0), (0, 1), (0, 1), (2, 1)),))
    nobody = operator.no_guides(2, 2)
    assert not np.asarray(jax.vmap(step, in_axes=(0, None, None))(nobody, jnp.asarray(5.0), jnp.zeros(3))[0]).any()


def test_tuned_threshold_separates_pushes_from_task_forces():
    rng = np.random.default_rng(0)
    B, T = 6, 200
    intent = np.zeros((B, T, 2), bool)
    intent[:, 80:120, 0] = True
    force = rng.normal(0.0, 2.0, (B, T, 2))
    force[:, 80:120, 0] += 30.0       # the pushes
    force[:, 20:25, 0] += 12.0        # a task contact, smaller than the pushes
    F_th, score = detection.tune_thresholds(force, intent, dt=0.01, grace_s=0.1)
    assert 12.0 + 6.0 < F_th[0] < 30.0 - 6.0 and score[0] == B     # in the gap between contact and pushes
    assert F_th[1] > np.abs(force[..., 1]).max()           # never meant: never triggers
    with pytest.raises(ValueError, match="non-finite"):
        detection.tune_thresholds(np.full((1, 3, 1), np.nan), np.zeros((1, 3, 1), bool), 0.01)


def test_config_errors_are_named():
    path = presets.path("tank_kmp_ring", "default")
    with pytest.raises(hconfig.ConfigError, match="tank.E_star must be in"):
        hconfig.parse(TankRingConfig, path, ["tank.E_star=[0.5,0.36,0.36,0.33,0.58,0.58]"])
    with pytest.raises(hconfig.ConfigError, match="operator.station_start"):
        hconfig.parse(TankRingConfig, path, ["operator.station_start=[7,6]"])
    with pytest.raises(hconfig.ConfigError, match="unknown config key"):
        hconfig.parse(TankRingConfig, path, ["eval.operatorz=3"])


@pytest.mark.slow
def test_mjx_matches_mujoco_grasping_lifting_and_pushed():
    """The ring scene on both backends (the Python loop of jitted ticks, which compiles far faster
    than one scanned episode on a CPU): the arm starts at the grasp, closes on the ring at once and
    lifts it while an operator pushes the forearm up: same TCP and ring paths and sensed wrench."""
    from cmpjax.control import impedance
    from cmpjax.sim import backends, experts, robots, rollout
    from cmpjax.sim.backends.mjx import DEEP_TREE_OPTIONS
    task = br.BearingRing()
    m = task.model("changed")
    phys = task.with_grip(task.sample_physics(jax.random.PRNGKey(0), 1, "changed"), 0.0, 10.0)
    q = robots.solve_ik(m, robots.fr3_info(tool="finger"), br.grasp_tcp(), br.Q_DOWN, q0=task.start_q())
    adr = [m.jnt_qposadr[m.joint(j).id] for j in robots.FR3_JOINTS]
    phys = phys.replace(qpos0=phys.qpos0.at[:, np.asarray(adr)].set(jnp.asarray(q, jnp.float32)))
    plan = operator.PushPlan(direction=(0.0, 0.0, 1.0), level_from=(0.05, 0.05), level=(0.3, 0.3), t_start=(0.1, 0.1),
                             t_end=(0.5, 0.5), lead_s=(0.3, 0.3), force=(30.0, 30.0), links=(6,))
    guides = operator.sample_guides(jax.random.PRNGKey(1), 1, (plan,))
    g = br.grasp_tcp()
    ex_ = experts.RingExpert(task)
    st = ex_.init_state(np.array([[0.0, 0.1, 0.4]]), np.array([[g, g, g + [0.0, 0.0, 0.05]]]), np.tile(br.Q_DOWN, (1, 3, 1)))
    out, opts = {}, {"mujoco": {}, "mjx": {"compiler_options": DEEP_TREE_OPTIONS}}   # fusion off: the deep tree
    for kind in ("mujoco", "mjx"):
        be = backends.make_backend(kind, task, "changed", **opts[kind])
        out[kind] = rollout.rollout(be, task, phys, lambda ps, o, k: (ps, ()), lambda es, p, obs, w, t, k: ex_.step(es, obs, w),
                                    key=jax.random.PRNGKey(0), executor_state0=st, states_batched=True,
                                    impedance_params=impedance.impedance_params(task.robot_info, control_dt=task.control_dt),
                                    event_state0=task.event_state(phys, guides), duration_s=0.4, scan=False)
    a, b = out["mujoco"], out["mjx"]
    assert bool(a.event_state.grasped[0]) and bool(b.event_state.grasped[0])
    assert float(a.log.body_pos[0, -1, 0, 2]) > br.RING_REST[2] + 0.01          # the ring is off its pad
    np.testing.assert_allclose(np.asarray(b.log.tcp_pos), np.asarray(a.log.tcp_pos), atol=2e-4)
    np.testing.assert_allclose(np.asarray(b.log.body_pos), np.asarray(a.log.body_pos), atol=5e-4)
    np.testing.assert_allclose(np.asarray(b.log.wrench[..., :3]), np.asarray(a.log.wrench[..., :3]), atol=0.5)
