"""MCB toggle scene: bistable torque profile, low-friction tip, expert vs do-nothing."""
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from cmpjax.sim import experts
from cmpjax.sim.tasks import get_task
from cmpjax.sim.tasks import mcb

TASK = get_task("mcb")


def test_bistable_torque_is_minus_gradient_of_double_well():
    phi = np.linspace(-mcb.PHI_STOP, mcb.PHI_STOP, 401)
    a = mcb.PHI0
    V = lambda p: mcb.BISTABLE_A * (p * p - a * a) ** 2          # independent potential
    h = 1e-6
    fd = -(V(phi + h) - V(phi - h)) / (2 * h)
    with jax.enable_x64(True):
        tau = np.asarray(mcb.bistable_torque(jnp.asarray(phi)))
    np.testing.assert_allclose(tau, fd, atol=1e-7)
    # equilibria at -PHI0 (off), 0 (barrier), +PHI0 (on); peak resistance TAU_PEAK at -PHI0/sqrt(3)
    for p0 in (-a, 0.0, a):
        assert abs(float(mcb.bistable_torque(p0))) < 1e-7
    sel = (phi > -a) & (phi < 0)
    res = -tau[sel]                                   # torque opposing the toggle direction
    assert res.min() > 0 and res.max() == pytest.approx(mcb.TAU_PEAK, rel=1e-3)
    assert phi[sel][np.argmax(res)] == pytest.approx(-a / math.sqrt(3), abs=2 * (phi[1] - phi[0]))
    # snap-through: past the barrier the torque drives the lever on
    assert np.all(tau[(phi > 1e-3) & (phi < a)] > 0)


def test_low_friction_condition_changes_only_tip_friction():
    m0, m1 = TASK.model("nominal"), TASK.model("challenging")
    tip = m0.geom("tool_finger").id
    assert m0.geom_friction[tip, 0] == pytest.approx(0.8) and m1.geom_friction[tip, 0] == pytest.approx(0.1)
    others = np.arange(m0.ngeom) != tip
    np.testing.assert_array_equal(m0.geom_friction[others], m1.geom_friction[others])
    np.testing.assert_array_equal(m0.geom_size, m1.geom_size)
    assert m0.geom_friction[m0.geom("lever_geom").id, 0] <= 0.1     # contact friction is the tip's


def _press(model, tangential):
    """C-engine press test: finger normal to the lever's off-side face at CONTACT_R, pushing 1 N
    into it plus ``tangential`` N along the lever toward its tip, 0.2 s; returns the finger's
    displacement along the lever [m] and the friction coefficients of the first contacts."""
    d = mujoco.MjData(model)
    phi = -mcb.PHI0
    a, n = (np.asarray(v) for v in mcb.lever_axes(jnp.asarray(phi)))
    c = np.asarray(mcb.SWITCH_POS) + mcb.CONTACT_R * a + 0.5 * mcb.LEVER_T * n
    jq = {j: model.jnt_qposadr[model.joint(j).id] for j in ("tool_x", "tool_ry", "lever_hinge")}
    d.qpos[jq["tool_x"]:jq["tool_x"] + 3] = c - np.asarray(mcb.TOOL_START) - 1e-4 * n
    d.qpos[jq["tool_ry"]] = phi
    d.qpos[jq["lever_hinge"]] = phi
    lever_dof = model.jnt_dofadr[model.joint("lever_hinge").id]
    act = [model.actuator(f"{j}_motor").id for j in ("tool_x", "tool_y", "tool_z", "tool_rx", "tool_ry", "tool_rz")]
    q_rot0 = d.qpos[jq["tool_ry"] - 1:jq["tool_ry"] + 2].copy()
    mujoco.mj_forward(model, d)
    p0 = d.site_xpos[model.site("tcp").id].copy()
    F = -1.0 * n + tangential * a
    fr = []
    for _ in range(200):
        d.qfrc_applied[lever_dof] = float(mcb.bistable_torque(d.qpos[jq["lever_hinge"]]))
        rot = d.qpos[jq["tool_ry"] - 1:jq["tool_ry"] + 2]
        d.ctrl[act] = np.concatenate([F, -5.0 * (rot - q_rot0)])
        mujoco.mj_step(model, d)
        fr = fr or [d.contact[i].friction[0] for i in range(d.ncon)]
    return float(np.dot(d.site_xpos[model.site("tcp").id] - p0, a)), fr


def test_slippery_tip_slides_off_where_nominal_tip_sticks():
    """Tangential/normal load 0.4 lies between the two friction coefficients (0.1 < 0.4 < 0.8)."""
    s_nom, fr_nom = _press(TASK.model("nominal"), 0.4)
    s_low, fr_low = _press(TASK.model("low_friction"), 0.4)
    assert fr_nom and fr_low and max(fr_nom) == pytest.approx(0.8) and max(fr_low) == pytest.approx(0.1)
    assert abs(s_nom) < 5e-4, s_nom
    assert s_low > 2e-3, s_low


def test_expert_toggles_and_do_nothing_fails():
    phys = TASK.sample_physics(jax.random.PRNGKey(1), 3)
    ctl = experts.Either(experts.get_expert(TASK), experts.Hold())
    s0 = ctl.init_state(jnp.array([True, True, False]), experts.initial_obs(TASK, "nominal", phys))
    res = experts.run(TASK, "nominal", phys, ctl, state0=s0)
    assert np.asarray(res.success).tolist() == [True, True, False]
    phi = np.asarray(res.final_obs.joint_pos[:, 0])
    assert np.all(phi[:2] > mcb.PHI_ON) and phi[2] < -mcb.PHI0 + math.radians(3)
    e = res.log.events
    assert not np.asarray(e.contact_lost)[:2].any() and not np.asarray(e.contact)[2].any()
    assert TASK.observe(jax.tree_util.tree_map(lambda x: x[0], res.final_obs)).shape == (11,)
