"""The ``mujoco`` backend's observation copy-out (``mujoco_obs``: span rows + batch gathers, contact
sensors) against MuJoCo's own API on an independent MjData per world (``mj_jacSite``,
``mj_fullM``, ``mj_contactForce`` over ``d.contact``, the MjData fields), on the tool and FR3
BoxFlip scenes in contact, the two-arm foam scene and the FR3 peg scene; the exact sum when a pair has more contacts than sensor slots (elliptic
and pyramidal cones); and the contact sensors leaving the physics bit-for-bit unchanged."""
import jax
import mujoco
import numpy as np
import pytest

from cmpjax.sim.backends import make_backend, mujoco_obs as mo
from cmpjax.sim.backends.common import scene_from_task
from cmpjax.sim.tasks import get_task

from test_sim_backends import TASK


def _drive(backend, task, B=3, ticks=40, seed=0):
    """Worlds after ``ticks`` control ticks of random joint torques around zero (the arms sag and
    touch; the box rests on its support)."""
    phys = task.sample_physics(jax.random.PRNGKey(seed), B)
    w = backend.reset(phys)
    rng = np.random.default_rng(seed)
    n = len(backend.index.arm_act)
    for _ in range(ticks):
        backend.step_control(w, rng.normal(scale=2.0, size=(B, n)))
    return phys, w


def _reference(scene, phys, w, i):
    """World i's raw observation from a fresh MjData of the model WITHOUT the pair sensors."""
    m = scene.model
    for name, val in phys.model.items():
        getattr(m, name)[...] = np.asarray(val[i], np.float64)
    d = mujoco.MjData(m)
    v, raw = w.views, w.raw
    d.time, d.qpos[:], d.qvel[:] = raw["time"][i], raw["qpos"][i], raw["qvel"][i]
    d.qacc_warmstart[:], d.ctrl[:], d.qfrc_applied[:] = v["qacc_warmstart"][i], v["ctrl"][i], v["qfrc"][i]
    mujoco.mj_forward(m, d)
    idx = scene.index
    A, nv = idx.n_arms, m.nv
    jac = np.zeros((A, 6, nv))
    for a, s in enumerate(idx.tcp_sites):
        mujoco.mj_jacSite(m, d, jac[a, :3], jac[a, 3:], int(s))
    M = np.zeros((nv, nv))
    mujoco.mj_fullM(m, d, M)
    pairs = [(set(mo.geoms_of(m, a)[1]), set(mo.geoms_of(m, b)[1])) for a, b in scene.sensors.contact_pairs]
    force = np.zeros(len(pairs))
    f6 = np.zeros(6)
    for c in range(d.ncon):
        g1, g2 = d.contact[c].geom
        mujoco.mj_contactForce(m, d, c, f6)
        for k, (ga, gb) in enumerate(pairs):
            if (g1 in ga and g2 in gb) or (g1 in gb and g2 in ga):
                force[k] += f6[0]
    return dict(jac=jac, M=M, frc=np.stack([getattr(d, f) for f in mo.FRC]),
                tcp_pos=d.site_xpos[idx.tcp_sites], tcp_mat=d.site_xmat[idx.tcp_sites],
                xpos=d.xpos[idx.body_ids], xquat=d.xquat[idx.body_ids], cvel=d.cvel[idx.body_ids],
                com_root=d.subtree_com[idx.body_root], contact_force=force)


@pytest.mark.parametrize("task_name,touches", [("boxflip", True), ("boxflip_fr3", True),
                                               ("foam", False), ("peg_cyl16", False)])   # foam: two arms
def test_copy_out_matches_the_mujoco_api(task_name, touches):
    task = get_task(task_name)
    be = make_backend("mujoco", task, n_threads=2)
    phys, w = _drive(be, task)
    scene = scene_from_task(task)
    touching = 0
    for i in range(w.n_worlds):
        assert not w.failed[i]
        ref = _reference(scene, phys, w, i)
        for name, want in ref.items():
            np.testing.assert_allclose(w.raw[name][i], want, rtol=1e-12, atol=1e-12, err_msg=name)
        touching += int(np.sum(ref["contact_force"] > 0))
    assert touching >= 1 or not touches    # the check saw contact forces


class _BoxFinger(type(TASK)):
    """TASK with a box-shaped finger (four contacts on the floor) and a chosen friction cone."""

    def __init__(self, cone):
        super().__init__("tool", floor=True, tracked_joints=TASK.sensors.tracked_joints,
                         robot_kwargs=dict(pos=(0.0, 0.0, 0.03)))
        self.cone = cone

    def build_spec(self, condition: str = "nominal"):
        spec = super().build_spec(condition)
        spec.option.cone = self.cone
        finger = spec.geom(TASK.sensors.contact_pairs[0][0])
        finger.type, finger.size = mujoco.mjtGeom.mjGEOM_BOX, [0.01, 0.01, 0.005]
        return spec


@pytest.mark.parametrize("cone", [mujoco.mjtCone.mjCONE_ELLIPTIC, mujoco.mjtCone.mjCONE_PYRAMIDAL])
def test_more_contacts_than_sensor_slots_are_summed_exactly(monkeypatch, cone):
    """A box finger pressed onto the floor: with one sensor slot the pair's force must come from
    the exact per-contact sum, equal to the reference and to the many-slot sensor."""
    task = _BoxFinger(cone)

    def pressed(backend):
        phys = task.sample_physics(jax.random.PRNGKey(0), 2)
        w = backend.reset(phys)
        n = len(backend.index.arm_act)
        push = np.zeros((2, n))
        push[:, 2] = -30.0                       # the carriage's z force [N]
        push[1, 0] = 5.0
        for _ in range(30):
            backend.step_control(w, push)
        return phys, w

    phys, many = pressed(make_backend("mujoco", task, n_threads=1))
    monkeypatch.setattr(mo, "PAIR_SLOTS", 1)
    be = make_backend("mujoco", task, n_threads=1)
    assert be.model.sensor_dim[-1] == 4            # one slot: found + a 3-vector force
    _, one = pressed(be)
    scene = scene_from_task(task)
    for i in range(2):
        found = one.views["span"][i, be._loop.plan.found[0]]
        assert found > 1, "the test needs a pair with several contacts"
        ref = _reference(scene, phys, one, i)["contact_force"]
        np.testing.assert_allclose(one.raw["contact_force"][i], ref, rtol=1e-12)
        np.testing.assert_allclose(many.raw["contact_force"][i], ref, rtol=1e-12)
        assert ref[0] > 1.0


def test_pair_sensors_leave_the_physics_unchanged():
    task = get_task("boxflip_fr3")
    scene = scene_from_task(task)
    assert scene.sensed_model.nsensor == scene.model.nsensor + len(task.sensors.contact_pairs)
    phys = task.sample_physics(jax.random.PRNGKey(1), 1)
    ds = [mujoco.MjData(m) for m in (scene.model, scene.sensed_model)]
    rng = np.random.default_rng(1)
    for d in ds:
        d.qpos[:] = np.asarray(phys.qpos0[0], np.float64)
    for _ in range(300):
        u = rng.normal(scale=2.0, size=scene.model.nu)
        for m, d in zip((scene.model, scene.sensed_model), ds):
            d.ctrl[:] = u
            mujoco.mj_step(m, d)
        for f in ("qpos", "qvel", "qacc_warmstart", "efc_force"):
            np.testing.assert_array_equal(getattr(ds[0], f), getattr(ds[1], f), err_msg=f)
    assert ds[1].ncon > 0


def test_plan_refuses_an_mjdata_of_another_model():
    task = get_task("boxflip")
    be = make_backend("mujoco", task, n_threads=1)
    other = mujoco.MjData(scene_from_task(get_task("boxflip_fr3")).sensed_model)
    with pytest.raises(ValueError, match="not where the observation plan expects it"):
        be._loop.plan.sources(other)
    with pytest.raises(ValueError, match="contact-pair sensors"):
        mo.obs_plan(be.scene.model, be.index.tcp_sites, be.index.body_ids, be.index.body_root, be.index.npair)
