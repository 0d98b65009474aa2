"""Scripted privileged experts for the task scenes (stand-ins for kinesthetic demonstrations),
direct replay of their recordings, and a runner that records them through ``sim.rollout``.

Expert interface (pure JAX, ONE world, ``lax.scan``-able; vmap at the call site):

    state = expert.init(obs)                                # obs: SimObs at reset
    state, ref = expert.step(state, obs, wrench)            # ref: control.impedance.ImpedanceRef

Experts are *privileged*: they read the object state in ``SimObs`` (box pose, lever angle, post
position) and the sensed wrench, and output impedance references (pose, SPD stiffness, feed-forward
wrench) at the control rate, which ``control.impedance.impedance_torque`` turns into torques.

``Replay`` is GIPD's "direct replay": it plays a recorded TCP pose trajectory with a stiff,
isotropic impedance and no force feedback (GIPD Sec. III-A: "Direct replay of a kinesthetic
trajectory can still fail because the controller does not know when force-responsive correction
should modify the nominal trajectory").

``run`` runs an expert or a replay on a batch of worlds through ``sim.rollout.rollout`` (any
backend), logging TCP pose, twist, base-frame wrench and events at the control rate;
``recording`` extracts the demonstration from its result. ``Hold`` is the do-nothing policy and
``Either`` mixes two controllers per world in one batch.

Reconstruction: the expert gains and rates are ours (the paper's demonstrations are kinesthetic);
all are constructor arguments.
"""
from __future__ import annotations

import functools

import math

import jax
import jax.numpy as jnp
from flax import struct

from cmpjax.control import impedance
from cmpjax.geometry import quaternion
from cmpjax.sim import backends, rollout
from cmpjax.sim.tasks import bearing_ring as _ring
from cmpjax.sim.tasks import boxflip as _bf
from cmpjax.sim.tasks import foam as _foam
from cmpjax.sim.tasks import lego as _lego
from cmpjax.sim.tasks import mcb as _mcb
from cmpjax.sim.tasks import assembly as _peg
from cmpjax.sim.tasks import shoe as _shoe
from cmpjax.sim.types import SimObs

_ROT_K = 3.0  # rotational stiffness of the tool experts [Nm/rad]


def _aniso_K(n, k_par, k_perp):
    """(3, 3) ``k_perp I + (k_par - k_perp) n n^T`` (GIPD eq. 7 form)."""
    return k_perp * jnp.eye(3) + (k_par - k_perp) * jnp.outer(n, n)


def _toward(p, target, vmax, dt):
    """Move ``p`` toward ``target`` by at most ``vmax * dt`` (rate-limited reference)."""
    d = target - p
    n = jnp.linalg.norm(d)
    s = jnp.minimum(1.0, vmax * dt / jnp.maximum(n, 1e-9))
    return p + s * d


# ------------------------------------------------------------------------------------------------
# BoxFlip expert
# ------------------------------------------------------------------------------------------------
@struct.dataclass
class FacePushState:
    """State of the face-pushing experts (BoxFlip, MCB). phase: 0 approach, 1 push, 2 release;
    ref: (3,) rate-limited reference [m]; force: adaptive push force [N]."""

    phase: jnp.ndarray
    ref: jnp.ndarray
    force: jnp.ndarray


class BoxFlipExpert:
    """Privileged BoxFlip expert: approach the far face below its top edge, push along the box's
    long axis with an adaptive feed-forward force that regulates the pivot rate (``omega_des``),
    compliant along the push (``k_par``) and stiff across it (``k_perp``), follow the rising face,
    and let go past the balance angle (the box then falls onto the ledge by itself)."""

    def __init__(self, task, *, v_approach=0.04, omega_des=0.8, k_force=80.0, f_min=1.0, f_max=60.0,
                 k_par=600.0, k_perp=1500.0, release_margin=math.radians(6.0)):
        self.task = task
        self.dt = task.control_dt
        self.v_approach, self.omega_des, self.k_force = v_approach, omega_des, k_force
        self.f_min, self.f_max, self.k_par, self.k_perp = f_min, f_max, k_par, k_perp
        self.release = _bf.BALANCE_ANGLE + release_margin

    def init(self, obs: SimObs) -> FacePushState:
        return FacePushState(phase=jnp.asarray(0, jnp.int32), ref=obs.robot.tcp_pos,
                                  force=jnp.asarray(self.f_min, jnp.float32))

    def step(self, s: FacePushState, obs: SimObs, wrench):
        c, q = obs.body_pos[0], obs.body_quat[0]
        xb = quaternion.rotate(q, jnp.array([1.0, 0.0, 0.0]))
        zb = quaternion.rotate(q, jnp.array([0.0, 0.0, 1.0]))
        p_face = c - xb * _bf.BOX_L / 2 + zb * (_bf.BOX_H / 2 - _bf.PUSH_DEPTH)
        theta = self.task.flip_angle(obs)
        omega = obs.body_vel[0, 4]
        touching = obs.contact_force[0] > 0.1
        phase = jnp.where((s.phase == 0) & touching, 1, s.phase)
        phase = jnp.where((phase == 1) & (theta > self.release), 2, phase)
        # Asymmetric integral law on the pivot rate: raise the push fast while too slow, lower it
        # slowly while too fast (dropping support lets the box fall back).
        err = self.omega_des - omega
        gain = jnp.where(err > 0, self.k_force, 0.15 * self.k_force)
        force = jnp.where(phase == 1, jnp.clip(s.force + gain * err * self.dt, self.f_min, self.f_max), 0.0)
        approach = _toward(s.ref, p_face + xb * 0.002, self.v_approach, self.dt)
        retreat = _toward(s.ref, p_face - xb * 0.04 + jnp.array([0.0, 0.0, 0.02]), self.v_approach, self.dt)
        ref = jnp.where(phase == 0, approach, jnp.where(phase == 1, p_face, retreat))
        K = jnp.where(phase == 1, _aniso_K(xb, self.k_par, self.k_perp), self.k_perp * jnp.eye(3))
        wff = jnp.concatenate([force * xb, jnp.zeros(3)])
        # Keep the finger normal to the far face: tool pitched with the box.
        pitch = jnp.where(phase == 1, theta, 0.0)
        quat = quaternion.multiply(quaternion.exp(jnp.stack([0.0, pitch, 0.0])),
                                   jnp.asarray(_bf.TOOL_QUAT, jnp.float32))
        out = impedance.impedance_ref(ref, quat, K, _ROT_K * jnp.eye(3), wrench_ff=wff)
        return FacePushState(phase=phase, ref=ref, force=force), out


# ------------------------------------------------------------------------------------------------
# MCB expert
# ------------------------------------------------------------------------------------------------
class MCBExpert:
    """Privileged MCB expert: approach the lever's -x face at ``CONTACT_R`` from the hinge with the
    finger normal to it, push along the face normal with an adaptive feed-forward force that
    regulates the lever rate (``phid_des``), compliant along the normal and stiff across it (so the
    tip keeps its height on the lever through the snap), follow past the toggle threshold, retract.
    Pushing along the normal needs no friction, so it also toggles with the slippery tip."""

    def __init__(self, task, *, v_approach=0.04, phid_des=1.5, k_force=25.0, f_min=0.3, f_max=15.0,
                 k_par=200.0, k_perp=1500.0, follow_margin=math.radians(6.0)):
        self.task = task
        self.dt = task.control_dt
        self.v_approach, self.phid_des, self.k_force = v_approach, phid_des, k_force
        self.f_min, self.f_max, self.k_par, self.k_perp = f_min, f_max, k_par, k_perp
        self.done_angle = _mcb.PHI_ON + follow_margin

    def init(self, obs: SimObs) -> FacePushState:
        return FacePushState(phase=jnp.asarray(0, jnp.int32), ref=obs.robot.tcp_pos,
                                  force=jnp.asarray(self.f_min, jnp.float32))

    def step(self, s: FacePushState, obs: SimObs, wrench):
        phi, phid = obs.joint_pos[0], obs.joint_vel[0]
        a, n = _mcb.lever_axes(phi)
        p_face = obs.body_pos[0] + _mcb.CONTACT_R * a + 0.5 * _mcb.LEVER_T * n
        touching = obs.contact_force[0] > 0.05
        phase = jnp.where((s.phase == 0) & touching, 1, s.phase)
        phase = jnp.where((phase == 1) & (phi > self.done_angle), 2, phase)
        err = self.phid_des - phid
        gain = jnp.where(err > 0, self.k_force, 0.15 * self.k_force)
        force = jnp.where(phase == 1, jnp.clip(s.force + gain * err * self.dt, self.f_min, self.f_max), 0.0)
        approach = _toward(s.ref, p_face - 0.001 * n, self.v_approach, self.dt)
        retreat = _toward(s.ref, p_face + 0.02 * n, self.v_approach, self.dt)
        ref = jnp.where(phase == 0, approach, jnp.where(phase == 1, p_face, retreat))
        K = jnp.where(phase == 1, _aniso_K(n, self.k_par, self.k_perp), self.k_perp * jnp.eye(3))
        wff = jnp.concatenate([-force * n, jnp.zeros(3)])
        quat = quaternion.multiply(quaternion.exp(jnp.stack([0.0, phi + _mcb.TILT, 0.0])),
                                   jnp.asarray(_mcb.TOOL_QUAT, jnp.float32))
        out = impedance.impedance_ref(ref, quat, K, _ROT_K * jnp.eye(3), wrench_ff=wff)
        return FacePushState(phase=phase, ref=ref, force=force), out


# ------------------------------------------------------------------------------------------------
# LEGO expert
# ------------------------------------------------------------------------------------------------
@struct.dataclass
class LegoExpertState:
    """phase: 0 align above the post, 1 insert (and keep pressing once seated); ref: (3,) [m];
    force: () downward feed-forward force [N]."""

    phase: jnp.ndarray
    ref: jnp.ndarray
    force: jnp.ndarray


def _yaw(q):
    x = quaternion.rotate(q, jnp.array([1.0, 0.0, 0.0]))
    return jnp.arctan2(x[1], x[0])


class LegoExpert:
    """Privileged LEGO expert: align the cavity over the post (position and yaw modulo 90 deg, from
    the post pose), descend at ``v_insert`` with a downward feed-forward force that starts at
    ``f_down`` and rises (``k_force`` N per m/s of missing descent speed, per second, up to
    ``f_max``) while the press fit holds the brick back, compliant along z (``k_z``) and moderately
    stiff laterally (``k_lat``, so the chamfer can centre the brick), and keep pressing once seated."""

    def __init__(self, task, *, v_align=0.05, v_insert=0.03, f_down=3.0, k_force=2000.0, f_max=25.0, k_z=300.0,
                 k_lat=1000.0, k_align=1500.0, hover=0.003, tol_xy=2e-4, tol_yaw=math.radians(0.3)):
        self.task = task
        self.dt = task.control_dt
        self.v_align, self.v_insert, self.f_down = v_align, v_insert, f_down
        self.k_force, self.f_max = k_force, f_max
        self.k_z, self.k_lat, self.k_align, self.hover = k_z, k_lat, k_align, hover
        self.tol_xy, self.tol_yaw = tol_xy, tol_yaw
        self.drop = _lego.CAP_T + _lego.CAVITY_DEPTH   # TCP height above the cavity opening

    def init(self, obs: SimObs) -> LegoExpertState:
        return LegoExpertState(phase=jnp.asarray(0, jnp.int32), ref=obs.robot.tcp_pos,
                               force=jnp.asarray(self.f_down, jnp.float32))

    def step(self, s: LegoExpertState, obs: SimObs, wrench):
        r = obs.robot
        post_top = obs.body_pos[0] + jnp.array([0.0, 0.0, _lego.POST_H])
        yb = _yaw(r.tcp_quat)
        dyaw = jnp.mod(_yaw(obs.body_quat[0]) - yb + math.pi / 4, math.pi / 2) - math.pi / 4
        quat = quaternion.multiply(quaternion.exp(jnp.stack([0.0, 0.0, yb + dyaw])),
                                   quaternion.multiply(quaternion.exp(jnp.stack([0.0, 0.0, -yb])), r.tcp_quat))
        hover = post_top + jnp.array([0.0, 0.0, self.drop + self.hover])
        err_xy = jnp.linalg.norm(self.task.opening(obs)[:2] - post_top[:2])
        aligned = (err_xy < self.tol_xy) & (jnp.abs(dyaw) < self.tol_yaw) & (jnp.abs(r.tcp_pos[2] - hover[2]) < 1e-3)
        phase = jnp.where((s.phase == 0) & aligned, 1, s.phase)
        seat = post_top + jnp.array([0.0, 0.0, self.drop - _lego.POST_H - 1e-3])
        ref_align = _toward(s.ref, hover, self.v_align, self.dt)
        ref_insert = _toward(jnp.concatenate([post_top[:2], s.ref[2:]]), seat, self.v_insert, self.dt)
        ref = jnp.where(phase == 0, ref_align, ref_insert)
        ez = jnp.array([0.0, 0.0, 1.0])
        K = jnp.where(phase == 0, self.k_align * jnp.eye(3), _aniso_K(ez, self.k_z, self.k_lat))
        slow = self.v_insert + r.tcp_vel[2]          # missing descent speed [m/s]
        force = jnp.clip(s.force + self.k_force * slow * self.dt, self.f_down, self.f_max)
        force = jnp.where(phase == 1, force, self.f_down)
        wff = jnp.where(phase == 1, -force, 0.0) * jnp.concatenate([ez, jnp.zeros(3)])
        out = impedance.impedance_ref(ref, quat, K, _ROT_K * jnp.eye(3), wrench_ff=wff)
        return LegoExpertState(phase=phase, ref=ref, force=force), out


# ------------------------------------------------------------------------------------------------
# Shoe-sole expert (DQ-CMP's kinesthetic demonstration)
# ------------------------------------------------------------------------------------------------
@struct.dataclass
class PathState:
    """Start TCP pose ``pos (3,)``, ``quat (4,)`` and start time ``t0 ()`` [s] of a scripted path."""

    pos: jnp.ndarray
    quat: jnp.ndarray
    t0: jnp.ndarray


def min_jerk(u):
    """Minimum-jerk time scaling ``10 u^3 - 15 u^4 + 6 u^5`` of ``u`` clipped to [0, 1]."""
    u = jnp.clip(u, 0.0, 1.0)
    return u ** 3 * (10.0 - 15.0 * u + 6.0 * u * u)


class ShoeExpert:
    """The shoe-sole demonstration (kinesthetic stand-in, DQ-CMP Fig. 2b): from the grasp, lift the
    tab and draw it over the shoe toward the toe while pitching the gripper, on a fixed path through
    ``via`` to ``goal`` (TCP positions [m]) with minimum-jerk timing over ``duration`` s, tracked
    stiffly (``k_pos`` N/m, ``k_rot`` Nm/rad) as an operator's hand would, without force feedback."""

    def __init__(self, task, *, duration=4.0, pitch=math.radians(35.0), k_pos=1500.0, k_rot=60.0):
        self.task, self.duration, self.k_pos, self.k_rot = task, duration, k_pos, k_rot
        heel, top = _shoe.HEEL_X, _shoe.SHOE_TOP
        self.via = jnp.array([heel + 0.04, 0.0, top + 0.10])
        self.goal = jnp.array([heel + _shoe.N_GLUED * _shoe.SEG_L, 0.0, top + 0.26])
        self.goal_quat = quaternion.multiply(quaternion.exp(jnp.array([0.0, -pitch, 0.0])),
                                             jnp.asarray(_shoe.TCP_QUAT, jnp.float32))

    def init(self, obs: SimObs) -> PathState:
        return PathState(pos=obs.robot.tcp_pos, quat=obs.robot.tcp_quat, t0=obs.time)

    def pose(self, s: PathState, t):
        """Scripted TCP pose ``(pos (3,), quat (4,))`` at time ``t`` [s]."""
        pts = jnp.stack([s.pos, self.via, self.goal])
        seg = jnp.linalg.norm(pts[1:] - pts[:-1], axis=-1)
        arc = min_jerk((t - s.t0) / self.duration) * jnp.sum(seg)
        first = arc < seg[0]
        u0 = arc / jnp.maximum(seg[0], 1e-9)
        u1 = (arc - seg[0]) / jnp.maximum(seg[1], 1e-9)
        pos = jnp.where(first, pts[0] + u0 * (pts[1] - pts[0]), pts[1] + u1 * (pts[2] - pts[1]))
        quat = quaternion.slerp(s.quat, self.goal_quat, arc / jnp.sum(seg))
        return pos, quat

    def step(self, s: PathState, obs: SimObs, wrench):
        pos, quat = self.pose(s, obs.time)
        return s, impedance.impedance_ref(pos, quat, self.k_pos * jnp.eye(3), self.k_rot * jnp.eye(3))


class FoamExpert:
    """The bimanual foam-in-box demonstration (DQ-CMP Fig. 7): both arms bend the strip into a U
    above the box (ends turned down and drawn together, ``bend_s`` s) and then lower it in
    (``insert_s`` s), on min-jerk paths through the task's ``bend_pose`` to its ``insert_pose``,
    tracked stiffly (``k_pos`` N/m, ``k_rot`` Nm/rad) per arm. State and references carry the arm axis."""

    def __init__(self, task, *, bend_s=2.0, insert_s=1.5, k_pos=1500.0, k_rot=60.0):
        self.task, self.bend_s, self.insert_s, self.k_pos, self.k_rot = task, bend_s, insert_s, k_pos, k_rot
        self.bend = tuple(jnp.asarray(a, jnp.float32) for a in _foam.bend_pose())
        self.insert = tuple(jnp.asarray(a, jnp.float32) for a in _foam.insert_pose())

    def init(self, obs: SimObs) -> PathState:
        return PathState(pos=obs.robot.tcp_pos, quat=obs.robot.tcp_quat, t0=obs.time)

    def pose(self, s: PathState, t):
        """Scripted TCP poses ``(pos (2, 3), quat (2, 4))`` at time ``t`` [s]."""
        u1 = min_jerk((t - s.t0) / self.bend_s)
        u2 = min_jerk((t - s.t0 - self.bend_s) / self.insert_s)
        pos = s.pos + u1 * (self.bend[0] - s.pos) + u2 * (self.insert[0] - self.bend[0])
        quat = jax.vmap(quaternion.slerp, in_axes=(0, 0, None))(s.quat, self.bend[1], u1)
        return pos, quat

    def step(self, s: PathState, obs: SimObs, wrench):
        pos, quat = self.pose(s, obs.time)
        ref = jax.vmap(lambda p, q: impedance.impedance_ref(p, q, self.k_pos * jnp.eye(3), self.k_rot * jnp.eye(3)))
        return s, ref(pos, quat)


@struct.dataclass
class KeyframeState:
    """A keyframed path of one world: times ``t (K,)`` [s], TCP positions ``pos (K, 3)`` and
    orientations ``quat (K, 4)``."""

    t: jnp.ndarray
    pos: jnp.ndarray
    quat: jnp.ndarray


def keyframe_pose(s: KeyframeState, t):
    """TCP pose ``(pos (3,), quat (4,))`` at time ``t`` on a keyframed path: minimum-jerk from each
    keyframe to the next (at rest at every keyframe), held before the first and after the last."""
    k = jnp.clip(jnp.searchsorted(s.t, t, side="right") - 1, 0, s.t.shape[0] - 2)
    u = min_jerk((t - s.t[k]) / jnp.maximum(s.t[k + 1] - s.t[k], 1e-9))
    return s.pos[k] + u * (s.pos[k + 1] - s.pos[k]), quaternion.slerp(s.quat[k], s.quat[k + 1], u)


class RingExpert:
    """The bearing-ring demonstration (kinesthetic stand-in, Energy tanks Sec. V-B): from the start,
    over the middle of the workspace to the pad, down to the ring's rim, grasp, lift, carry it over
    to the station while tilting it to the peg's lean, slide it down the peg, let go and back off
    along the peg, on keyframes (``keyframes``) tracked stiffly (``k_pos`` N/m, ``k_rot`` Nm/rad).
    The gripper closes at ``T_CLOSE`` and opens at ``T_OPEN`` [s]. Per demonstration the free-space
    keyframes vary by a few centimetres and the grasp and insertion ones by a millimetre
    (``demo_keyframes``): diverse where the task allows it, consistent where it is precise, as the
    paper asks of its demonstrators (Sec. VI)."""

    T_CLOSE, T_OPEN = 3.8, 8.5
    # keyframe: (time [s], name, spread of the demonstrations at it: position [m], rotation [rad])
    KEYS = ((0.0, "start", 0.0, 0.0), (0.8, "start", 0.0, 0.0), (2.0, "middle", 0.06, 0.08),
            (3.0, "pregrasp", 0.004, 0.02), (3.7, "grasp", 0.001, 0.005), (4.2, "grasp", 0.001, 0.005),
            (4.8, "lift", 0.02, 0.05), (5.8, "transfer", 0.06, 0.08), (6.8, "above_peg", 0.006, 0.02),
            (7.3, "above_peg", 0.006, 0.02), (8.3, "on_peg", 0.001, 0.005), (8.8, "on_peg", 0.001, 0.005),
            (9.5, "retract", 0.03, 0.05), (10.0, "retract", 0.03, 0.05))

    def __init__(self, task, *, k_pos=1500.0, k_rot=60.0):
        self.task, self.k_pos, self.k_rot = task, k_pos, k_rot

    @staticmethod
    def keyframes(shift: float = 0.0, clear: float | None = None):
        """Nominal keyframes ``(t (K,), pos (K, 3), quat (K, 4))`` for a station moved ``shift`` m
        along +x; ``clear`` [m] raises the middle keyframe to that height (over the obstacle)."""
        import numpy as np
        down, tilt = np.asarray(_ring.Q_DOWN), _ring.tilt_quat()
        a = np.asarray(_ring.PEG_AXIS)
        rim = np.array([_ring.RIM_OFFSET, 0.0, 0.0])
        base = _ring.peg_base(shift)
        g = _ring.grasp_tcp()
        poses = {"start": (np.asarray(_ring.START_POS), down),
                 "middle": (np.array([0.43, -0.22, 0.15 if clear is None else clear]), down),
                 "pregrasp": (g + np.array([0.0, 0.0, 0.08]), down), "grasp": (g, down),
                 "lift": (g + np.array([0.0, 0.0, 0.10]), down),
                 "transfer": (np.array([0.46 + shift, 0.08, 0.24]), tilt),
                 "above_peg": (base + a * (_ring.PEG_LEN + 0.03) - rim, tilt),
                 "on_peg": (base + a * _ring.RING_ON_PEG - rim, tilt),
                 "retract": (base + a * (_ring.PEG_LEN + 0.05) - rim, tilt)}
        t = np.array([k[0] for k in RingExpert.KEYS])
        pos = np.stack([poses[k[1]][0] for k in RingExpert.KEYS])
        quat = np.stack([poses[k[1]][1] for k in RingExpert.KEYS])
        return t, pos, quat

    @classmethod
    def demo_keyframes(cls, key, n: int, shift: float = 0.0):
        """``n`` demonstrations' keyframes ``(t (n, K), pos (n, K, 3), quat (n, K, 4))``: the nominal
        ones, each keyframe moved by uniform offsets within its spread (a keyframe used twice, a
        stop, moves once)."""
        import numpy as np
        t, pos, quat = cls.keyframes(shift)
        names = [k[1] for k in cls.KEYS]
        uniq = list(dict.fromkeys(names))
        k1, k2 = jax.random.split(key)
        dp = np.asarray(jax.random.uniform(k1, (n, len(uniq), 3), minval=-1.0, maxval=1.0))
        dr = np.asarray(jax.random.uniform(k2, (n, len(uniq), 3), minval=-1.0, maxval=1.0))
        spread = {k[1]: (k[2], k[3]) for k in cls.KEYS}
        idx = np.array([uniq.index(nm) for nm in names])
        sp = np.array([spread[nm][0] for nm in uniq])[None, :, None]
        sr = np.array([spread[nm][1] for nm in uniq])[None, :, None]
        pos = pos[None] + (dp * sp)[:, idx]
        dq = np.asarray(quaternion.exp(jnp.asarray((dr * sr)[:, idx])))
        quat = np.asarray(quaternion.multiply(jnp.asarray(dq), jnp.asarray(np.broadcast_to(quat, dq.shape[:-1] + (4,)))))
        return np.broadcast_to(t, (n, t.size)).copy(), pos, quat

    def init_state(self, t, pos, quat) -> KeyframeState:
        f = jnp.float32
        return KeyframeState(t=jnp.asarray(t, f), pos=jnp.asarray(pos, f), quat=jnp.asarray(quat, f))

    def init(self, obs: SimObs) -> KeyframeState:
        return self.init_state(*self.keyframes())

    def step(self, s: KeyframeState, obs: SimObs, wrench):
        pos, quat = keyframe_pose(s, obs.time)
        return s, impedance.impedance_ref(pos, quat, self.k_pos * jnp.eye(3), self.k_rot * jnp.eye(3))


# ------------------------------------------------------------------------------------------------
# Peg-in-hole expert (uMPC-ART's kinesthetic demonstration)
# ------------------------------------------------------------------------------------------------
@struct.dataclass
class PegExpertState:
    """phase: 0 align above the hole, 1 insert; ref: (3,) rate-limited reference [m]; target: (3,)
    the hole top centre it aims at [m]."""

    phase: jnp.ndarray
    ref: jnp.ndarray
    target: jnp.ndarray


class PegExpert:
    """Peg-in-hole expert: bring the peg tip ``hover`` m above its target (stiff ``k_align``), then
    descend at ``v_insert`` with a downward feed-forward force ``f_down`` [N], compliant along z
    (``k_z``) and laterally (``k_lat``) so the chamfer and the grasp can centre the peg, to
    ``INSERT_DEPTH`` + 5 mm below the target, and keep pressing there; the tool stays pointing down
    (``k_rot``). ``init`` aims at the TRUE hole (privileged, from its tracked pose: the
    demonstrator); ``init_at(obs, goal)`` aims at a given goal, e.g. the known one, which is a
    blind insertion that fails once the goal error exceeds the chamfer and the clearance."""

    def __init__(self, task, *, v_align=0.05, v_insert=0.02, f_down=4.0, k_z=300.0, k_lat=600.0,
                 k_align=1500.0, k_rot=60.0, hover=0.003, tol_xy=2e-4):
        self.task, self.dt = task, task.control_dt
        self.v_align, self.v_insert, self.f_down = v_align, v_insert, f_down
        self.k_z, self.k_lat, self.k_align, self.k_rot = k_z, k_lat, k_align, k_rot
        self.hover, self.tol_xy = hover, tol_xy

    def init(self, obs: SimObs) -> PegExpertState:
        return self.init_at(obs, obs.body_pos[1])

    def init_at(self, obs: SimObs, goal) -> PegExpertState:
        return PegExpertState(phase=jnp.asarray(0, jnp.int32), ref=obs.robot.tcp_pos, target=jnp.asarray(goal))

    def step(self, s: PegExpertState, obs: SimObs, wrench):
        r, top = obs.robot, s.target
        hover = top + jnp.array([0.0, 0.0, self.hover])
        aligned = (jnp.linalg.norm(r.tcp_pos[:2] - top[:2]) < self.tol_xy) & (jnp.abs(r.tcp_pos[2] - hover[2]) < 1e-3)
        phase = jnp.where((s.phase == 0) & aligned, 1, s.phase)
        bottom = top - jnp.array([0.0, 0.0, _peg.INSERT_DEPTH + 0.005])
        ref = jnp.where(phase == 0, _toward(s.ref, hover, self.v_align, self.dt),
                        _toward(jnp.concatenate([top[:2], s.ref[2:]]), bottom, self.v_insert, self.dt))
        ez = jnp.array([0.0, 0.0, 1.0])
        K = jnp.where(phase == 0, self.k_align * jnp.eye(3), _aniso_K(ez, self.k_z, self.k_lat))
        wff = jnp.where(phase == 1, -self.f_down, 0.0) * jnp.concatenate([ez, jnp.zeros(3)])
        out = impedance.impedance_ref(ref, jnp.asarray(_peg.Q_DOWN, r.tcp_quat.dtype), K, self.k_rot * jnp.eye(3),
                                      wrench_ff=wff)
        return s.replace(phase=phase, ref=ref), out


# ------------------------------------------------------------------------------------------------
# Direct replay
# ------------------------------------------------------------------------------------------------
@struct.dataclass
class Recording:
    """A recorded demonstration at the control rate (one world; a batch has a leading (B,) axis).

    Attributes: tcp_pos (T, 3) [m]; tcp_quat (T, 4) wxyz; tcp_vel (T, 6) [m/s, rad/s] world;
      wrench (T, 6) sensed base-frame wrench on the robot [N, Nm]; progress (T,) task progress;
      success () the demonstration's physical success.
    """

    tcp_pos: jnp.ndarray
    tcp_quat: jnp.ndarray
    tcp_vel: jnp.ndarray
    wrench: jnp.ndarray
    progress: jnp.ndarray
    success: jnp.ndarray


def recording(result) -> Recording:
    """The demonstration part (what a kinesthetic recording holds) of a ``rollout.RolloutResult``
    logged at every control tick."""
    log = result.log
    return Recording(tcp_pos=log.tcp_pos, tcp_quat=log.tcp_quat, tcp_vel=log.tcp_vel, wrench=log.wrench,
                     progress=log.events.progress, success=result.success)


@struct.dataclass
class ReplayState:
    """Replay state: tick index ``t`` () and the world's Recording ``rec``."""

    t: jnp.ndarray
    rec: Recording


class Replay:
    """GIPD's direct replay: the recorded TCP pose (and twist, as velocity reference) tracked with a
    stiff isotropic impedance (``k_pos`` N/m, ``k_rot`` Nm/rad), no feed-forward force and no force
    feedback. Its state carries the recording (pass one per world); past the end it holds the last
    sample."""

    def __init__(self, *, k_pos=3000.0, k_rot=30.0):
        self.k_pos, self.k_rot = k_pos, k_rot

    def init_state(self, rec: Recording) -> ReplayState:
        return ReplayState(t=jnp.zeros(rec.tcp_pos.shape[:-2], jnp.int32), rec=rec)

    def step(self, s: ReplayState, obs: SimObs, wrench):
        rec = s.rec
        i = jnp.minimum(s.t, rec.tcp_pos.shape[0] - 1)
        ref = impedance.impedance_ref(rec.tcp_pos[i], rec.tcp_quat[i], self.k_pos * jnp.eye(3),
                                      self.k_rot * jnp.eye(3), vel=rec.tcp_vel[i])
        return s.replace(t=s.t + 1), ref


class Hold:
    """Do-nothing policy: hold the initial TCP pose with a stiff impedance (``k_pos``, ``k_rot``)."""

    def __init__(self, *, k_pos=1500.0, k_rot=3.0):
        self.k_pos, self.k_rot = k_pos, k_rot

    def init(self, obs: SimObs):
        return (obs.robot.tcp_pos, obs.robot.tcp_quat)

    def step(self, s, obs: SimObs, wrench):
        ref = lambda p, q: impedance.impedance_ref(p, q, self.k_pos * jnp.eye(3), self.k_rot * jnp.eye(3))
        return s, (ref if s[0].ndim == 1 else jax.vmap(ref))(s[0], s[1])   # one arm, or (A,) arms


class Either:
    """Per-world choice between two controllers in one batch (e.g. expert vs do-nothing in one
    rollout): state ``(use_a (), state_a, state_b)``; both step, the chosen reference is used.
    ``init`` needs ``use_a``: call ``init_state(use_a (B,), obs0)`` with the batched first obs."""

    def __init__(self, a, b):
        self.a, self.b = a, b

    def init_state(self, use_a, obs0):
        return (jnp.asarray(use_a, bool), jax.vmap(self.a.init)(obs0), jax.vmap(self.b.init)(obs0))

    def step(self, s, obs: SimObs, wrench):
        use_a, sa, sb = s
        sa, ra = self.a.step(sa, obs, wrench)
        sb, rb = self.b.step(sb, obs, wrench)
        return (use_a, sa, sb), jax.tree_util.tree_map(lambda x, y: jnp.where(use_a, x, y), ra, rb)


# ------------------------------------------------------------------------------------------------
# Closed loop through sim.rollout
# ------------------------------------------------------------------------------------------------
def initial_obs(task, condition: str, physics, backend: str = "mujoco"):
    """Batched SimObs of the worlds of ``physics`` at reset (to build controller states)."""
    be = backends.make_backend(backend, task, condition)
    return be.observe(be.reset(physics))


def run(task, condition: str, physics, controller, *, state0=None, backend: str = "mujoco", key=None,
        duration_s: float | None = None, n_threads: int | None = None, camera=None,
        privileged: bool = False):
    """Run ``controller`` (an expert, or ``Replay``) on B worlds through ``sim.rollout.rollout``,
    logging every control tick.

    Args:
      task: a Task.  condition: its condition.  physics: PhysicsParams (leading B).
      controller: ``step(state, obs, wrench) -> (state, ImpedanceRef)``; its batched initial state
        is ``state0`` if given, else ``vmap(controller.init)`` of the initial observation.
      backend: ``sim.backends.make_backend`` kind, or a backend built for ``task``/``condition``
        (e.g. an ``mjx`` backend with ``level_barriers`` or ``compiler_options``).  key: PRNG key
        (default 0).  n_threads: mujoco-backend workers, only with a backend kind.
      duration_s: default ``task.max_time_s``.
      camera: ``sim.camera.CameraParams``: the logged ``policy_obs`` and, unless ``privileged``, the
        controller see the objects through that camera.

    Returns:
      rollout.RolloutResult (log with leading (B, T) at the control rate).
    """
    if isinstance(backend, str):
        be = backends.make_backend(backend, task, condition, **({} if n_threads is None else {"n_threads": n_threads}))
    elif n_threads is not None:
        raise ValueError("experts.run: n_threads applies to a backend kind, not to a built backend")
    else:
        be = backend
    B = physics.qpos0.shape[0]
    if state0 is None:
        obs0 = be.observe(be.reset(physics))
        state0 = jax.vmap(controller.init)(obs0)

    ip = impedance.impedance_params_per_arm(task.robot_infos, control_dt=task.control_dt)
    return rollout.rollout(be, task, physics, _no_policy, _executor_for(controller),
                           key=jax.random.PRNGKey(0) if key is None else key,
                           impedance_params=ip, policy_state0=jnp.zeros((B,)), executor_state0=state0,
                           states_batched=True, duration_s=duration_s, log_every=1, camera=camera,
                           privileged_executor=privileged)


def _no_policy(ps, obs, k):
    return ps, ()


@functools.lru_cache(maxsize=64)
def _executor_for(controller):
    """The rollout executor of ``controller``, one function object per controller, so that
    repeated :func:`run` calls with the same controller reuse the rollout's compiled tick."""
    def executor_fn(es, plan, obs, wrench, t_plan, k):
        return controller.step(es, obs, wrench)
    return executor_fn


def get_expert(task, **kwargs):
    """The scripted expert of ``task`` (its registered ``TaskSpec.expert``); kwargs go to its constructor."""
    from cmpjax.sim.tasks import TASKS
    return globals()[TASKS.get(task.name).expert](task, **kwargs)
