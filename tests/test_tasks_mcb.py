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


class _Bench:
    """C-engine bench: the lever at "off", the finger placed ``offset`` (3,) m from the push point on
    its -x face (``CONTACT_R`` from the hinge) and pitched by ``pitch`` rad; the tool is driven by
    force (:meth:`step`: translational force (3,) N, rotation held by a spring) while the lever
    gets its bistable torque."""

    def __init__(self, model, offset, pitch):
        self.m, self.d = model, mujoco.MjData(model)
        phi = -mcb.PHI0
        self.a, self.n = (np.asarray(v) for v in mcb.lever_axes(jnp.asarray(phi)))
        c = np.asarray(mcb.SWITCH_POS) + mcb.CONTACT_R * self.a + 0.5 * mcb.LEVER_T * self.n + offset
        self.jq = {j: model.jnt_qposadr[model.joint(j).id] for j in ("tool_x", "tool_ry", "lever_hinge")}
        self.d.qpos[self.jq["tool_x"]:self.jq["tool_x"] + 3] = c - np.asarray(mcb.TOOL_START)
        self.d.qpos[self.jq["tool_ry"]] = pitch
        self.d.qpos[self.jq["lever_hinge"]] = phi
        self.lever_dof, self.tool_dof = (model.jnt_dofadr[model.joint(j).id] for j in ("lever_hinge", "tool_x"))
        self.act = [model.actuator(f"{j}_motor").id for j in ("tool_x", "tool_y", "tool_z", "tool_rx", "tool_ry", "tool_rz")]
        self.rot0 = self.rot.copy()
        mujoco.mj_forward(model, self.d)

    @property
    def rot(self):
        return self.d.qpos[self.jq["tool_ry"] - 1:self.jq["tool_ry"] + 2]

    @property
    def tcp(self):
        return self.d.site_xpos[self.m.site("tcp").id]

    @property
    def phi(self):
        return float(self.d.qpos[self.jq["lever_hinge"]])

    def step(self, force):
        self.d.qfrc_applied[self.lever_dof] = float(mcb.bistable_torque(self.phi))
        self.d.ctrl[self.act] = np.concatenate([force, -5.0 * (self.rot - self.rot0)])
        mujoco.mj_step(self.m, self.d)


def _press(model, tangential):
    """Finger normal to the lever's off-side face at the push point, pushing 1 N into it plus
    ``tangential`` N along the lever toward its tip, 0.2 s; returns the finger's displacement
    along the lever [m] and the friction coefficients of the first contacts."""
    n0 = np.asarray(mcb.lever_axes(jnp.asarray(-mcb.PHI0))[1])
    b = _Bench(model, -1e-4 * n0, -mcb.PHI0 + mcb.TILT)
    p0 = b.tcp.copy()
    fr = []
    for _ in range(200):
        b.step(-1.0 * b.n + tangential * b.a)
        fr = fr or [b.d.contact[i].friction[0] for i in range(b.d.ncon)]
    return float(np.dot(b.tcp - p0, b.a)), fr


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


def _horizontal_push(model, kz, dz):
    """A push that ignores the lever's rotation: the finger, level and starting 3 mm off the face at
    the push point raised by ``dz`` m, tracks a reference moving along +x at 5 cm/s (1500 N/m) and
    holds its height with stiffness ``kz`` N/m, 1.5 s. Returns (largest lever angle [rad], final
    TCP height above the hinge [m])."""
    n0 = np.asarray(mcb.lever_axes(jnp.asarray(-mcb.PHI0))[1])
    b = _Bench(model, 3e-3 * n0 + np.array([0.0, 0.0, dz]), 0.0)
    p0, phi_max = b.tcp.copy(), b.phi
    for k in range(1500):
        p, v = b.tcp, b.d.qvel[b.tool_dof:b.tool_dof + 3]
        x_ref = p0[0] + min(0.05 * k * model.opt.timestep, 0.02)
        b.step([1500.0 * (x_ref - p[0]) - 60 * v[0], -1500.0 * (p[1] - p0[1]) - 60 * v[1],
                -kz * (p[2] - p0[2]) - 0.05 * kz * v[2]])
        phi_max = max(phi_max, b.phi)
    return phi_max, float(b.tcp[2] - mcb.SWITCH_POS[2])


def test_resistance_drives_the_finger_off_the_rounded_tip():
    """The lever leans away from the robot, so its resistance pushes the finger toward the tip: a
    vertically compliant horizontal push rides over the tip with the slippery tip and toggles with
    the nominal one; 2 mm too high (the margin is 1.5 mm) it rides over with either."""
    nom, low = TASK.model("nominal"), TASK.model("low_friction")
    over = mcb.LEVER_LEN + 0.5 * mcb.LEVER_T          # the TCP ends above the tip: it rode over
    phi, z = _horizontal_push(nom, 300.0, 0.0)
    assert phi > mcb.PHI_ON and z < over
    phi, z = _horizontal_push(low, 300.0, 0.0)
    assert phi < 0.0 and z > over                      # never reached the barrier
    for model in (nom, low):
        phi, z = _horizontal_push(model, 3000.0, 0.002)
        assert phi < 0.0 and z > over
    assert mcb.TAU_PEAK / mcb.CONTACT_R == pytest.approx(7.0)
    assert mcb.LEVER_LEN - mcb.CONTACT_R == pytest.approx(0.0015)
