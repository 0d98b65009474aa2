"""CRP's simulated hand (sim/hand.py, sim/hand_sim.py, sim/tasks/hand_grasp.py), its motor currents
(methods/crp/current_model.py) and the scripted teleoperator (methods/crp/teleop.py), against
closed forms and physics: the PD law of eq. 26, eqs. 19-22 inverted, the water's weight."""
import jax
import mujoco
import numpy as np
import pytest

from cmpjax.methods.crp import current_model as cm
from cmpjax.methods.crp import episodes, pipeline, teleop
from cmpjax.methods.crp.config import CRPConfig
from cmpjax.sim import hand, hand_sim
from cmpjax.sim.tasks import hand_grasp as hg
from cmpjax.sim.tasks.hand_objects import GRASP_OBJECTS, get_object

KW = dict(current_params=pipeline.current_params(), sensor_params=cm.SensorParams(), nthread=2)


class Hold:
    """Holds a fixed command (e.g. the open hand)."""

    def __init__(self, cmd):
        self.cmd = np.asarray(cmd, float)

    def init(self, B):
        return None

    def step(self, st, t, obs, current):
        return st, np.broadcast_to(self.cmd, (obs.q.shape[0], self.cmd.size)).copy()


def _batch(objects, condition="nominal"):
    sc = hg.HandScene("grasp")
    models = [hg.build_model(o) for o in objects]
    return hand_sim.HandBatch(models, np.stack([sc.initial_qpos(m, condition) for m in models]), sc.info.n,
                              hg.SUBSTEPS, nthread=1)


def test_hand_has_16_joints_on_position_pd_and_tracks_a_reference():
    info = hand.hand_info("wrist")
    assert len(hand.HAND_JOINTS) == 16 and info.n == 17 and info.joints[0] == "lift"
    b = _batch(["foam_cup"], "free_space")
    m = b.models[0]
    kp, tmax = hand.HandParams().joint_gains()
    ref = np.zeros(17)
    ref[1:] = 0.5 * hand.Q_FIST
    ref[0] = 0.03
    for _ in range(60):                          # 2 s
        obs = b.step(ref[None])
    # at rest the PD balances the cable spring within the Coulomb friction band (eqs. 21-22, 26):
    # kp (ref - q) = k_cable q +- c, so q lies in [(kp ref - c), (kp ref + c)] / (kp + k_cable)
    hp = hand.HandParams()
    lo, hi = (kp * ref[1:] - hp.c * 1.01) / (kp + hp.k_cable), (kp * ref[1:] + hp.c * 1.01) / (kp + hp.k_cable)
    assert np.all((obs.q[0, 1:] >= lo - 2e-3) & (obs.q[0, 1:] <= hi + 2e-3)), (obs.q[0, 1:], lo, hi)
    assert obs.q[0, 0] == pytest.approx(ref[0], abs=1e-3)
    # the actuator torque is the PD law of CRP eq. 26 with MuJoCo's gains
    for i, name in enumerate(hand.HAND_JOINTS):
        a = m.actuator(f"{name}_act").id
        assert m.actuator_gainprm[a, 0] == pytest.approx(kp[i])
        want = kp[i] * (ref[1 + i] - obs.q[0, 1 + i]) + m.actuator_biasprm[a, 2] * obs.qd[0, 1 + i]
        assert obs.tau[0, 1 + i] == pytest.approx(np.clip(want, -tmax[i], tmax[i]), abs=1e-6)
    assert not b.diverged.any()
    b.close()


def test_bad_shapes_and_masses_are_refused():
    b = _batch(["grape"])
    with pytest.raises(ValueError, match=r"ctrl must have shape \(1, 17\)"):
        b.step(np.zeros((1, 16)))
    with pytest.raises(ValueError, match="masses must be > 0"):
        b.set_object_mass(np.array([-1.0]))
    with pytest.raises(ValueError, match="unknown object 'pear'"):
        get_object("pear")
    with pytest.raises(ValueError, match="no condition 'wet'"):
        hg.HandScene("grasp").check_condition("wet")
    b.close()


def test_sensed_current_inverts_eqs_19_to_22_and_adds_quantisation_and_spikes(x64):
    p = pipeline.current_params()
    rng = np.random.default_rng(0)
    tau, q, qd = rng.normal(0, 0.2, (3, 4000, 16))
    quiet = cm.SensorParams(quant_step=0.0, spike_prob=0.0)
    I = np.asarray(cm.sensed_current(p.replace(noise_std=0.0), quiet, tau, q, qd, jax.random.key(0)))
    # eq. 19 alone: the motor's torque through the torque constant (friction and cable cancel)
    np.testing.assert_allclose(I, np.asarray(p.I0) + tau / 0.5, rtol=1e-9)
    # eqs. 20-22: the joint torque recovered from the current is the motor torque less friction and cable
    tj = np.asarray(cm.joint_torque(p, I, q, qd))
    np.testing.assert_allclose(tj, tau - np.asarray(cm.friction(p, qd)) - p.k_cable * q, atol=1e-9)
    s = cm.SensorParams()
    Iq = np.asarray(cm.sensed_current(p.replace(noise_std=0.0), s, tau, q, qd, jax.random.key(1)))
    steps = Iq / float(s.quant_step)
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)             # on the driver's grid
    spikes = np.abs(Iq - I) > 0.1
    assert 0.001 < spikes.mean() < 0.004                                       # spike_prob 0.002
    assert np.abs(Iq - I)[~spikes].max() <= 0.5 * float(s.quant_step) + 1e-9  # elsewhere only rounding


def test_current_rises_with_the_grip_on_an_object():
    """Squeezing the apple harder (a deeper reference) draws more current, as eqs. 19-22 say."""
    currents, forces = [], []
    for depth in (0.45, 0.6, 0.75):
        b = _batch(["apple"])
        cmd = np.zeros(17)
        cmd[1:] = depth * hand.Q_FIST
        for _ in range(45):
            obs = b.step(cmd[None])
        I = np.asarray(cm.sensed_current(KW["current_params"], cm.SensorParams(spike_prob=0.0), obs.tau[:, 1:],
                                         obs.q[:, 1:], obs.qd[:, 1:], jax.random.key(0)))
        flex = [i for i, n in enumerate(hand.HAND_JOINTS) if n.endswith("mcp")]
        currents.append(float(I[0, flex].sum()))
        forces.append(float(obs.pad_force.max()))
        b.close()
    assert forces[0] > 0.3 and np.all(np.diff(forces) > 0), forces
    assert np.all(np.diff(currents) > 0.05), currents


def test_teleoperator_grasps_every_object_and_an_open_hand_lifts_none():
    cfg = CRPConfig()
    sc = hg.HandScene("grasp")
    rng = np.random.default_rng(3)
    objs = tuple(o.name for o in GRASP_OBJECTS) * 2
    w = episodes.sample_worlds(sc, "nominal", objs, rng)
    intent = teleop.sample_intent(cfg.operator, rng, w.B)
    lg = episodes.run(sc, w, teleop.Teleoperator(cfg.operator, intent, w, sc.info, sc.control_dt, rng), jax.random.key(0), **KW)
    r = pipeline.outcomes(cfg, w, lg, intent)
    assert r["success"].sum() >= 18, list(zip(objs, r["reason"]))
    open_hand = np.zeros(17)
    open_hand[0] = 0.06                           # lifts, never closes
    lg = episodes.run(sc, w, Hold(open_hand), jax.random.key(0), **KW)
    r = pipeline.outcomes(cfg, w, lg, intent)
    assert not r["success"].any() and set(r["reason"]) == {"dropped"}
    # the raw glove (no one regularising) crushes the soft objects
    lg = episodes.run(sc, w, teleop.Teleoperator(cfg.operator, intent, w, sc.info, sc.control_dt, rng, regulate=False),
                      jax.random.key(0), **KW)
    r = pipeline.outcomes(cfg, w, lg, intent)
    for soft in ("grape", "foam_cup"):
        assert r["crushed"][np.array(objs) == soft].all(), soft


def test_bottle_mass_follows_its_schedule_and_its_weight_reaches_the_lift():
    cfg = CRPConfig(task="bottle")
    sc = hg.HandScene("bottle")
    rng = np.random.default_rng(0)
    w = episodes.sample_worlds(sc, "rising_load", ("bottle",) * 3, rng)
    intent = teleop.sample_intent(cfg.operator, rng, w.B)
    lg = episodes.run(sc, w, teleop.Teleoperator(cfg.operator, intent, w, sc.info, sc.control_dt, rng), jax.random.key(0), **KW)
    base = get_object("bottle").mass
    want = base + 0.25 * np.clip((lg.t[None] - w.pour_start[:, None]) / w.pour_time[:, None], 0, 1)
    np.testing.assert_allclose(lg.mass, want, rtol=1e-6)
    r = pipeline.outcomes(cfg, w, lg, intent)
    assert r["hold"].all(), r["reason"]
    # the lift carries the water: its actuator force grows by 0.25 kg * g between before and after the pour
    before = np.array([lg.tau[b, np.searchsorted(lg.t, w.pour_start[b]) - 5, 0] for b in range(3)])
    after = lg.tau[:, -5:, 0].mean(axis=1)
    np.testing.assert_allclose(after - before, 0.25 * 9.81, rtol=0.1)
    # the empty bottle crushes at 2.5 N, the full one at 6 N
    np.testing.assert_allclose(lg.crush[:, 0], 2.5)
    np.testing.assert_allclose(lg.crush[:, -1], 6.0)


def test_a_bad_command_is_held_and_a_diverged_world_is_isolated():
    class NaNFirst(Hold):
        def step(self, st, t, obs, current):
            st, cmd = super().step(st, t, obs, current)
            cmd[0] = np.nan
            return st, cmd
    sc = hg.HandScene("grasp")
    w = episodes.sample_worlds(sc, "nominal", ("apple", "grape"), np.random.default_rng(0))
    cmd = np.zeros(17)
    cmd[1:] = 0.3 * hand.Q_FIST
    lg = episodes.run(sc, w, NaNFirst(cmd), jax.random.key(0), **KW)
    assert lg.bad_command.tolist() == [True, False] and not lg.diverged.any()
    assert np.isfinite(lg.q).all() and np.abs(lg.q[0, -1, 1:]).max() < 0.05    # world 0 held the open hand
    b = _batch(["apple", "grape"])
    b.state[0, 1:] = np.nan                                                   # a broken world
    b.step(np.zeros((2, 17)))
    assert b.diverged.tolist() == [True, False] and np.isfinite(b.observe().q[1]).all()
    b.close()


def test_free_space_moves_the_object_out_of_reach():
    sc = hg.HandScene("grasp")
    m = hg.build_model("apple")
    q = sc.initial_qpos(m, "free_space")
    d = mujoco.MjData(m)
    d.qpos[:] = q
    mujoco.mj_forward(m, d)
    assert d.xpos[m.body("object").id][1] == pytest.approx(hg.FREE_SPACE_Y)


def test_the_hand_on_an_fr3_grasps_and_the_arm_lifts_it():
    """mount="fr3": the FR3's seven joints on position PD hold the palm level above the table at the
    solved grasp configuration, and the lift map raises it by the glove's 6 cm."""
    cfg = CRPConfig(mount="fr3")
    sc = hg.HandScene("grasp", "fr3")
    assert sc.info.n == 23 and sc.info.hand == slice(7, 23)
    rng = np.random.default_rng(1)
    w = episodes.sample_worlds(sc, "nominal", ("apple", "grape", "steel_ruler"), rng)
    intent = teleop.sample_intent(cfg.operator, rng, w.B)
    lg = episodes.run(sc, w, teleop.Teleoperator(cfg.operator, intent, w, sc.info, sc.control_dt, rng),
                      jax.random.key(0), **KW)
    np.testing.assert_allclose(lg.palm_z[:, 0], hg.WRIST_Z, atol=2e-3)
    np.testing.assert_allclose(lg.palm_z[:, -1] - lg.palm_z[:, 0], cfg.operator.lift_height, atol=5e-3)
    r = pipeline.outcomes(cfg, w, lg, intent)
    assert r["success"].all(), r["reason"]
