"""The uMPC-ART assembly experiment (experiments/umpc_art_assembly.py) on a tiny configuration, one
run shared by the checks: the demonstration succeeds and its wDMPs reproduce it; the assistive
insertions succeed; the GMM scores the nominal insertion as certain and jammed contact as
uncertain; the saved tables agree with the saved trials; resume reuses every stage. Then the
closed loop's parts against independent truth: the controller's own FR3 model against MuJoCo's,
the rendered contact model against its formula, a diverging world isolated, bad input refused."""
import json
import runpy

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from cmpjax.control import impedance
from cmpjax.control.robot_state import RobotState
from cmpjax.harness import config as hconfig
from cmpjax.harness.config import ConfigError
from cmpjax.io.runs import load_npz
from cmpjax.learn import spectral
from cmpjax.methods.umpc_art import closed_loop as cl
from cmpjax.methods.umpc_art import learning, pipeline
from cmpjax.methods.umpc_art import policy as pol
from cmpjax.methods.umpc_art.config import UMPCARTConfig
from cmpjax.sim import robots
from cmpjax.sim.tasks import get_task
from conftest import tiny_run

TINY = ["eval.trials=1", "eval.methods=[cic,umpc_art_r]", "eval.parts=[peg_cyl16]", "eval.episode_s=2",
        "assist.worlds=2", "assist.duration_s=4.5", "policy.explore_s=1.0", "policy.detect_s=1.0",
        "classifier.windows=[32]", "classifier.overlaps=[0.5]", "classifier.pools=[4]", "classifier.rho_lb=[0.6]",
        "classifier.rho_ub=[0.9]", "gmm.ks=[1,2]", "gmm.regs=[0.1]", "gmm.validation_worlds=2", "backend=mujoco", "n_threads=1"]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    exp = runpy.run_path("experiments/umpc_art_assembly.py")["EXPERIMENT"]
    return tiny_run(tmp_path_factory, exp, TINY)


def test_learning_protocol_and_outputs(run_dir):
    for name in ("config.yaml", "stages.json", "metrics.json", "tables.md", "outcomes.png", "fig7.png",
                 "fig8_peg_cyl16.png", *(f"data/peg_cyl16/{f}.npz" for f in ("demo", "assist", "classifier", "uncertainty"))):
        assert (run_dir / name).is_file(), name
    m = json.loads((run_dir / "metrics.json").read_text())
    assert list(m["training"]) == ["peg_cyl16"]          # only the families of eval.parts are trained
    m = {**m, **m["training"]["peg_cyl16"]}
    assert m["demo"]["success"]
    assert m["skill"]["reproduction_rmse_mm"] < 1.0
    assert abs(m["skill"]["insert_offset_mm"][2] + 30.0) < 2.0          # the insertion goes 30 mm down
    assert m["assist"]["insertions"]["success"] == 2                     # the operator-aligned insertions work
    a = load_npz(run_dir / "data" / "peg_cyl16" / "assist.npz")
    detect = (a["stage"] == pol.Stage.DETECT).sum(1) * float(a["dt"])
    np.testing.assert_allclose(detect[a["kind"] != "insertion"], 1.0, atol=0.01)   # the whole check is recorded
    u = m["uncertainty"]
    assert u["S_insertion"] < 0.05 and u["S_jammed"] > 0.5               # jammed contact reads as out of distribution
    assert u["reg"] == 0.1 and 0.0 <= u["nominal_certain"] <= 1.0       # scored on closed-loop validation worlds
    assert "| uMPC-ART r+ |" in (run_dir / "tables.md").read_text()


def test_tables_agree_with_the_saved_trials(run_dir):
    m = json.loads((run_dir / "metrics.json").read_text())
    d = load_npz(run_dir / "data" / "eval_peg_cyl16.npz")
    for meth in ("cic", "umpc_art_r"):
        sel = d["method"] == meth
        cell = m["eval"]["peg_cyl16"]["cells"][meth]
        assert cell["success"] == int(d["success"][sel].sum()) and cell["n"] == int(sel.sum())
        assert cell["reasons"] == {str(o): int((d["outcome"][sel] == o).sum()) for o in set(d["outcome"][sel])}
    # CIC neither explores nor checks the alignment; uMPC-ART r+ does both within 2 s
    stages = {meth: set(np.unique(d["stage"][d["method"] == meth]).tolist()) for meth in ("cic", "umpc_art_r")}
    assert not stages["cic"] & {pol.Stage.EXPLORE, pol.Stage.DETECT}
    assert pol.Stage.EXPLORE in stages["umpc_art_r"]


def test_resume_reuses_every_stage(run_dir, capsys):
    exp = runpy.run_path("experiments/umpc_art_assembly.py")["EXPERIMENT"]
    from cmpjax.harness import cli
    cli.main(exp, ["--out", str(run_dir.parents[1]), "--resume", str(run_dir)])
    out = capsys.readouterr().out
    assert out.count("done earlier, reusing its outputs") == 6 and "policy steps" not in out


# ------------------------------------------------------------------------------------------------
# The closed loop's parts
# ------------------------------------------------------------------------------------------------
def test_controller_model_matches_mujoco(x64):
    """The controller's own FR3 model of the peg scene (DH chain + the flange's lumped payload)
    against MuJoCo's at random arm configurations (grasp at rest): TCP pose, Jacobian, the arm
    block of the mass matrix and the gravity torque."""
    task = get_task("peg_cyl12")
    m = task.model("nominal")
    model = cl.arm_model(m)
    d = mujoco.MjData(m)
    rng = np.random.default_rng(0)
    site = m.site("tcp").id
    for _ in range(4):
        q = rng.uniform(np.array(robots.FR3_Q_MIN) * 0.7, np.array(robots.FR3_Q_MAX) * 0.7)
        d.qpos[:] = 0.0
        d.qpos[:7] = q
        d.qvel[:] = 0.0
        mujoco.mj_forward(m, d)
        p, R = model.fk(jnp.asarray(q))
        np.testing.assert_allclose(p, d.site_xpos[site], atol=1e-9)
        np.testing.assert_allclose(R, d.site_xmat[site].reshape(3, 3), atol=1e-9)
        jp, jr = np.zeros((3, m.nv)), np.zeros((3, m.nv))
        mujoco.mj_jacSite(m, d, jp, jr, site)
        np.testing.assert_allclose(model.jacobian(jnp.asarray(q)), np.vstack([jp, jr])[:, :7], atol=1e-9)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        np.testing.assert_allclose(model.inertia(jnp.asarray(q)), M[:7, :7], atol=1e-6)
        np.testing.assert_allclose(model.bias(jnp.asarray(q), jnp.zeros(7)), d.qfrc_bias[:7], atol=1e-6)


def test_stage_forces_act_at_the_tcp(x64):
    """A stage force ``F`` is rendered as ``J^T [F, 0]`` with the TCP Jacobian: MuJoCo's
    generalised force of ``F`` applied at the TCP point (``mj_applyFT``), on the arm's joints. The
    paper's ``[F, r_EE x F]`` with the base-frame EE position would add a moment of about
    ``|r_EE| |F|`` there (what the stage policy and the retraction used to render)."""
    task = get_task("peg_cyl16")
    m = task.model("nominal")
    model = cl.arm_model(m)
    d = mujoco.MjData(m)
    site = m.site("tcp").id
    rng = np.random.default_rng(1)
    for _ in range(3):
        d.qpos[:] = 0.0
        d.qpos[:7] = rng.uniform(np.array(robots.FR3_Q_MIN) * 0.5, np.array(robots.FR3_Q_MAX) * 0.5)
        mujoco.mj_forward(m, d)
        F = rng.normal(size=3) * 5.0
        qfrc = np.zeros(m.nv)
        mujoco.mj_applyFT(m, d, F, np.zeros(3), d.site_xpos[site], m.site_bodyid[site], qfrc)
        J = np.asarray(model.jacobian(jnp.asarray(d.qpos[:7])))
        np.testing.assert_allclose(J.T @ np.r_[F, 0.0, 0.0, 0.0], qfrc[:7], atol=1e-9)
        lever = J.T @ np.r_[F, np.cross(d.site_xpos[site], F)]
        assert np.abs(lever - qfrc[:7]).max() > 0.1


def test_mpc_target_is_an_admittance_across_the_axis():
    """The MPC's IK target: the reference displaced by ``c (I - n n^T)(F_stage + F_sensed)``, so a
    free stage force moves it across the axis by ``c F`` and not along it, a balanced contact
    (the surface pushes back with the stage force) leaves it on the reference, and it stays
    within ``reach`` of the TCP."""
    skill = cl.Skill(policy=None, demo_goal=None, mpc=None, compliance=None, classifier=None, uncertainty=None,
                     reach=0.003, lateral_compliance=5e-4)
    n = jnp.array([0.0, 0.0, -1.0])
    p_ref, tcp = jnp.array([0.5, 0.0, 0.05]), jnp.array([0.5, 0.0, 0.05])
    f = jnp.array([2.0, -1.0, -5.0])
    got = cl.mpc_target(skill, p_ref, n, f, jnp.zeros(3), tcp)
    np.testing.assert_allclose(got, p_ref + 5e-4 * np.array([2.0, -1.0, 0.0]), atol=1e-9)
    np.testing.assert_allclose(cl.mpc_target(skill, p_ref, n, f, -f, tcp), p_ref, atol=1e-9)
    far = cl.mpc_target(skill, p_ref + jnp.array([0.0, 0.01, 0.0]), n, jnp.zeros(3), jnp.zeros(3), tcp)
    np.testing.assert_allclose(far, tcp + jnp.array([0.0, 0.003, 0.0]), atol=1e-9)
    stiff = cl.mpc_target(skill.replace(lateral_compliance=0.0), p_ref, n, f, jnp.zeros(3), tcp)
    np.testing.assert_allclose(stiff, p_ref, atol=1e-12)


def test_cim_worlds_leave_the_assembly_axis_to_the_cim():
    """Worlds that render a CIM drop the MPC's task weights along ``n_d`` (translation and the
    rotation about it); the MPC baseline (``K = 0``) keeps all of them."""
    from cmpjax.control import ampc
    w = jnp.arange(1.0, 7.0)
    skill = cl.Skill(policy=None, demo_goal=None, mpc=ampc.Params(model=None, dt=0.004, w_q=None, w_qd=None, w_u=None,
                                                                  q_min=None, q_max=None, qd_max=None, tau_max=None,
                                                                  w_task=w),
                     compliance=None, classifier=None, uncertainty=None)
    n = jnp.array([0.0, 0.0, -1.0])
    knob = lambda k: cl.make_knobs(mpc=True, law=cl.LAW_UNCERTAINTY, k_lin=k, k_ang=(0.0, 0.0), retract=True,  # noqa: E731
                                   explore_s=1.0, check_alignment=True, max_retries=1)
    np.testing.assert_allclose(cl.mpc_params(skill, knob((100.0, 1500.0)), n).w_task, [1, 2, 0, 4, 5, 0])
    np.testing.assert_allclose(cl.mpc_params(skill, knob((0.0, 0.0)), n).w_task, w)


def test_check_streams_are_labelled_by_where_the_peg_was():
    """A stream is aligned when the peg's tip went below the chamfers (into the bore) in a tenth of
    the check's ticks: pushed in and out of the bore (aligned), resting on the chamfer or the
    surface (not), deep but never in the check (not)."""
    from cmpjax.sim.tasks import assembly_parts as ap
    from cmpjax.sim.tasks.assembly import TIP_Z as L
    top = np.full(3, 0.05)
    T = 40
    stage = np.full((3, T), pol.Stage.EXPLORE, np.int8)
    stage[:2, 10:30] = pol.Stage.DETECT
    tip = np.full((3, T), 0.05)
    tip[0, 10:30] = 0.05 - np.where(np.arange(20) % 10 < 3, 0.004, 0.0008)   # in the bore 30% of the check
    tip[1, 10:30] = 0.05 - 0.9 * (ap.CHAMFER + ap.PEG_CHAMFER)              # on the chamfer
    tip[2] = 0.0                                                            # deep, never checked
    np.testing.assert_array_equal(pipeline.entered_during_check(tip + L, top, stage), [True, False, False])


def _robot_state(seed=0, n=7):
    r = np.random.default_rng(seed)
    A = r.normal(size=(n, n))
    return RobotState(q=jnp.asarray(r.normal(size=n)), qd=jnp.asarray(r.normal(size=n)),
                      tcp_pos=jnp.asarray(r.normal(size=3)), tcp_quat=jnp.array([0.0, 1.0, 0.0, 0.0]),
                      tcp_vel=jnp.zeros(6), jac=jnp.asarray(r.normal(size=(6, n))),
                      mass=jnp.asarray(A @ A.T + n * np.eye(n)), bias=jnp.asarray(r.normal(size=n)),
                      tau_ext=jnp.zeros(n))


def test_controller_renders_the_contact_model_and_holds_safely(x64):
    """MPC worlds apply ``u + J^T (K e - D J qd + lambda_d)`` (built here by hand), CIC worlds the
    impedance law; a non-finite MPC torque gives the safe hold."""
    info = robots.fr3_info(tool="none")
    ip = impedance.impedance_params(info, control_dt=0.002, dtau_max=float("inf"))
    st = _robot_state()
    K = np.array([0.0, 0.0, 800.0, 0.0, 0.0, 60.0])
    D = 2.0 * np.sqrt(K)
    lam = np.array([1.0, -2.0, -5.0, 0.1, 0.0, 0.2])
    ref = impedance.impedance_ref(jnp.asarray(st.tcp_pos) + jnp.array([0.001, 0.0, -0.01]), jnp.array([0.0, 1.0, 0.0, 0.0]),
                                  jnp.diag(K[:3]), jnp.diag(K[3:]), wrench_ff=jnp.asarray(lam))
    u = jnp.asarray(np.linspace(-3, 3, 7))
    cmd = cl.Command(ref=ref, D=jnp.asarray(D), tau_mpc=u, mpc=jnp.asarray(True))
    e = np.concatenate([[0.001, 0.0, -0.01], np.zeros(3)])
    want = np.asarray(u) + np.asarray(st.jac).T @ (K * e - D * (np.asarray(st.jac) @ np.asarray(st.qd)) + lam)
    want = np.clip(want, -np.asarray(info.tau_max), np.asarray(info.tau_max))
    np.testing.assert_allclose(cl.controller(ip, st, cmd, None), want, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(cl.controller(ip, st, cmd.replace(mpc=jnp.asarray(False)), None),
                               impedance.impedance_torque(ip, st, ref, None), rtol=1e-12)
    bad = cl.controller(ip, st, cmd.replace(tau_mpc=u.at[2].set(jnp.nan)), None)
    np.testing.assert_allclose(bad, impedance.safe_hold(ip, st), rtol=1e-12)


def test_a_diverging_world_fails_alone(run_dir):
    """One world starts with a huge joint velocity and diverges: it fails its trial with a reason,
    and the other world (CIC, the same start otherwise) runs on and stays finite."""
    cfg = hconfig.parse(UMPCARTConfig, None, TINY)
    ctx = pipeline.Context(cfg, str(run_dir))
    task = get_task("peg_cyl16")
    phys = task.sample_physics(jax.random.PRNGKey(3), 2, "uncertain")
    phys = phys.replace(qvel0=phys.qvel0.at[1, :7].set(1e4))
    knobs = pipeline.stack_knobs([pipeline.METHODS.get("cic").load_impl().knobs(cfg)] * 2)
    res, _ = ctx.run("diverge", "peg_cyl16", "uncertain", phys, knobs, ctx.skill("peg_cyl16"), 0.2, 5)
    failed = np.asarray(res.failed)
    assert failed[1] and not failed[0]
    assert np.isfinite(np.asarray(res.log.tcp_pos)[0]).all()


def test_bad_input_is_refused():
    with pytest.raises(ValueError, match="k_lin must be"):
        cl.make_knobs(mpc=True, law=cl.LAW_UNCERTAINTY, k_lin=(500.0, 100.0), k_ang=(1.0, 1.0), retract=True,
                      explore_s=1.0, check_alignment=True, max_retries=1)
    with pytest.raises(ValueError, match="law must be"):
        cl.make_knobs(mpc=True, law=7, k_lin=(1.0, 2.0), k_ang=(1.0, 1.0), retract=True,
                      explore_s=1.0, check_alignment=True, max_retries=1)
    with pytest.raises(ValueError, match=r"must have shape \(\.\.\., 6\), got \(100, 5\)"):   # 5 channels
        learning.fit_classifier(spectral.SpectralParams(window=32, hop=16), cl.art.DDVFAParams(),
                                [np.zeros((100, 5), np.float32)])
    with pytest.raises(ValueError, match="as long as one window"):
        learning.fit_classifier(spectral.SpectralParams(window=32, hop=16), cl.art.DDVFAParams(), [np.zeros((10, 6))])
    with pytest.raises(ConfigError, match="PSD"):
        hconfig.parse(UMPCARTConfig, None, ["compliance.k_lin=[500,100]"])
    with pytest.raises(ConfigError, match="'mpc.lateral_compliance' must be >= 0"):
        hconfig.parse(UMPCARTConfig, None, ["mpc.lateral_compliance=-1e-4"])
    with pytest.raises(ConfigError, match="eval.condition must be one of nominal, uncertain, far"):
        hconfig.parse(UMPCARTConfig, None, ["eval.condition=hard"])
    with pytest.raises(ConfigError, match="not a uMPC-ART"):
        hconfig.parse(UMPCARTConfig, None, ["eval.methods=[dq_cmp]"])
    with pytest.raises(ConfigError, match="one part per task family"):
        hconfig.parse(UMPCARTConfig, None, ["train_parts=[peg_cyl16,gear_40]"])
    with pytest.raises(ConfigError, match="eval part 'plug_2prong' is of the 'plug' family, which no entry"):
        hconfig.parse(UMPCARTConfig, None, ["train_parts=[peg_cyl16]", "eval.parts=[peg_cyl8,plug_2prong]"])
    with pytest.raises(ValueError, match="never reaches"):
        learning.segment_demo(np.tile([0.5, 0.0, 0.08], (50, 1)), hole_top=0.05)


def test_tour_notebook_runs(run_dir, run_tour):
    text = run_tour("umpc_art_tour", run_dir)
    assert "wDMP reproduction: max position error" in text and "median S: nominal insertion" in text
    assert "recognised (label >= 0)" in text and "trials in" in text
