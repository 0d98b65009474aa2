"""Algorithm 1 of the energy-tank paper as a rollout executor, for a held pose (Energy tanks
Sec. IV, the fixed-pose experiment of Sec. V-A), and the force-threshold detector it is compared
with.

Every control tick, per Cartesian DoF ``m`` of the TCP ``[x, y, z, rx, ry, rz]``:

    P_in,m = xdot_m F_e,m                        (eq. 2; F_e the sensed wrench on the robot)
    E_m   <- tank step with P_d(sigma2_m)        (eqs. 3-4, 14-15: ``control.energy_tank.step``)
    K_m    = K_P,m (1 - h_m) + K_min,m h_m       (eq. 16)
    h_m >= h_th: a via-point on DoF m at its current value (eq. 17, D = diag(trigger))

``F_e`` is the rollout's sensed TCP wrench, ``(J J^T)^-1 J tau_ext``: the eq.-9 estimate from
the external joint torques, whose momentum-observer form is a first-order low-pass of the same
torques (``control.observer``; tests/test_operator.py checks that); give the rollout
``sensing_params(cutoff_hz=K_o / (2 pi))`` to include the observer's lag. For a held pose the
KMP's reference is one point with a constant variance ``sigma2 (6,)`` per DoF (the paper's
``Sigma``), held as the paper's ``xi``: position and axis-angle orientation (world frame, the
rotation from the starting orientation ``quat0``, so the chart is centred away from its cut). A
via-point on DoF ``m`` moves that one coordinate of the held ``xi`` to the TCP's (and keeps it
there once the person lets go); nothing else of the reference changes.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from cmpjax.control import energy_tank, impedance
from cmpjax.geometry import quaternion
from cmpjax.primitives import kmp


@struct.dataclass
class HoldState:
    """One world: ``tank`` (energy_tank.State, (6,)), the held reference ``xi (6,)`` (position [m],
    axis-angle rotation from ``quat0 (4,)`` [rad], world frame) and the KMP variance per DoF
    ``sigma2 (6,)`` [m^2, rad^2]."""

    tank: energy_tank.State
    xi: jnp.ndarray
    quat0: jnp.ndarray
    sigma2: jnp.ndarray


def pose_xi(pos, quat, quat0) -> jnp.ndarray:
    """``(..., 6)`` position and axis-angle rotation from ``quat0`` (world frame) of TCP poses
    ``pos (..., 3)``, ``quat (..., 4)``."""
    return jnp.concatenate([jnp.asarray(pos, jnp.float32), quaternion.log_at(quat0, quat)], -1)


def init_hold(pos, quat, sigma2) -> HoldState:
    """Empty tanks holding ``pos (..., 3)``, ``quat (..., 4)`` with variances ``sigma2 (..., 6)``."""
    quat = jnp.asarray(quat, jnp.float32)
    xi = pose_xi(pos, quat, quat)
    return HoldState(tank=energy_tank.State(E=jnp.zeros_like(xi)), xi=xi, quat0=quat,
                     sigma2=jnp.broadcast_to(jnp.asarray(sigma2, jnp.float32), xi.shape))


def hold_step(params: energy_tank.Params, es: HoldState, plan, obs, wrench, t_plan, key):
    """Rollout executor (``ParamFn(hold_step, params)``; module docstring). Logs ``aux``: tank
    energies ``E``, ratios ``h``, stiffness ``K`` and the via-point mask ``trigger`` (6,) each."""
    r = obs.robot
    tank, out = energy_tank.step(params, es.tank, energy_tank.Inputs(xdot=r.tcp_vel, F_e=wrench, sigma2=es.sigma2))
    trig = out.trigger & out.valid
    xi = jnp.where(trig, pose_xi(r.tcp_pos, r.tcp_quat, es.quat0), es.xi)      # eq. 17 per DoF
    quat = quaternion.exp_at(es.quat0, xi[3:])
    ref = impedance.impedance_ref(xi[:3], quat, jnp.diag(out.K[:3]), jnp.diag(out.K[3:]))
    aux = {"E": out.E, "h": out.h, "K": out.K, "trigger": trig}
    return es.replace(tank=tank, xi=xi), ref, aux


@struct.dataclass
class ThresholdParams:
    """The force-threshold baseline: DoF ``m`` counts as corrected while ``|F_e,m| > F_th,m``
    (``(6,)`` [N, Nm]); it then holds stiffness ``K_min`` in that DoF (else ``K_P``, both ``(6,)``)
    and takes the same DoF-specific via-points as the tanks."""

    F_th: jnp.ndarray
    K_P: jnp.ndarray
    K_min: jnp.ndarray


def threshold_params(F_th, K_P=(1000.0, 1000.0, 1000.0, 100.0, 100.0, 100.0), K_min=None) -> ThresholdParams:
    """:class:`ThresholdParams` (``K_min`` defaults to ``0.1 K_P``, like the tanks').

    Raises:
      ValueError: a non-positive threshold, or ``K_min`` above ``K_P``.
    """
    f = jnp.float32
    F_th, K_P = jnp.broadcast_to(jnp.asarray(F_th, f), (6,)), jnp.broadcast_to(jnp.asarray(K_P, f), (6,))
    K_min = 0.1 * K_P if K_min is None else jnp.broadcast_to(jnp.asarray(K_min, f), (6,))
    if not bool(jnp.all(F_th > 0)) or not bool(jnp.all((K_min >= 0) & (K_min <= K_P))):
        raise ValueError(f"need F_th > 0 and 0 <= K_min <= K_P, got F_th={F_th}, K_P={K_P}, K_min={K_min}")
    return ThresholdParams(F_th=F_th, K_P=K_P, K_min=K_min)


def threshold_step(params: ThresholdParams, es: HoldState, plan, obs, wrench, t_plan, key):
    """Rollout executor of the threshold baseline (``ParamFn(threshold_step, params)``, the same
    :class:`HoldState`; its tank is unused). Logs ``aux``: ``K`` and ``trigger`` (6,). A non-finite
    wrench triggers nothing."""
    r = obs.robot
    trig = jnp.isfinite(wrench) & (jnp.abs(jnp.where(jnp.isfinite(wrench), wrench, 0.0)) > params.F_th)
    K = jnp.where(trig, params.K_min, params.K_P)
    xi = jnp.where(trig, pose_xi(r.tcp_pos, r.tcp_quat, es.quat0), es.xi)
    ref = impedance.impedance_ref(xi[:3], quaternion.exp_at(es.quat0, xi[3:]), jnp.diag(K[:3]), jnp.diag(K[3:]))
    return es.replace(xi=xi), ref, {"K": K, "trigger": trig}


# ------------------------------------------------------------------------------------------------
# A learned skill: Algorithm 1 on a KMP (Energy tanks Sec. V-B)
# ------------------------------------------------------------------------------------------------
@struct.dataclass
class SkillParams:
    """What the skill executors share: the ``tank`` (energy_tank.Params, (6,)), the ``kmp``
    hyperparameters, the learned KMP variance ``kmp_var (N, 6)`` on the skill's inputs (eq. 15's
    sigma2), the skill's ``duration ()`` [s], the via-point variance ``gamma ()`` (eq. 17), and for
    the threshold baseline ``F_th (6,)`` [N, Nm] with its stiffnesses ``K_P``, ``K_min (6,)``;
    ``window`` (static) reference points per KMP evaluation (``kmp.predict_diag_local``)."""

    tank: energy_tank.Params
    kmp: kmp.KMPParams
    kmp_var: jnp.ndarray
    duration: jnp.ndarray
    gamma: jnp.ndarray
    F_th: jnp.ndarray
    K_P: jnp.ndarray
    K_min: jnp.ndarray
    window: int = struct.field(pytree_node=False, default=30)


@struct.dataclass
class SkillState:
    """One world's corrected skill: per Cartesian DoF its KMP inputs ``s (N, 6)``, means
    ``mu (N, 6)`` and variances ``var (N, 6)`` (a via-point replaces one DoF's slot), the via-point
    mask ``via (N, 6)``, the chart centre ``quat0 (4,)`` and the DoF tanks ``tank`` ((6,))."""

    tank: energy_tank.State
    s: jnp.ndarray
    mu: jnp.ndarray
    var: jnp.ndarray
    via: jnp.ndarray
    quat0: jnp.ndarray


def init_skill(skill) -> SkillState:
    """The learned skill (``tank_kmp.skill.Skill``), uncorrected, with empty tanks."""
    n = skill.s.shape[0]
    return SkillState(tank=energy_tank.State(E=jnp.zeros(6, jnp.float32)), s=jnp.broadcast_to(skill.s[:, None], (n, 6)),
                      mu=skill.mu[:, :6], var=skill.var[:, :6], via=jnp.zeros((n, 6), bool), quat0=skill.quat0)


def skill_params(skill, tank: energy_tank.Params, kmp_params: kmp.KMPParams, *, gamma: float = 1e-5,
                 F_th=(15.0, 15.0, 15.0, 3.0, 3.0, 3.0), window: int = 30) -> SkillParams:
    """:class:`SkillParams` for ``skill`` with the tanks ``tank`` (whose ``K_P``/``K_min`` the
    threshold baseline uses too).

    Raises:
      ValueError: a non-positive ``gamma`` or threshold.
    """
    F_th = jnp.broadcast_to(jnp.asarray(F_th, jnp.float32), (6,))
    if not gamma > 0 or not bool(jnp.all(F_th > 0)):
        raise ValueError(f"need gamma > 0 and F_th > 0, got gamma={gamma}, F_th={F_th}")
    return SkillParams(tank=tank, kmp=kmp_params, kmp_var=skill.kmp_var, duration=skill.duration,
                       gamma=jnp.asarray(gamma, jnp.float32), F_th=F_th, K_P=tank.K_P, K_min=tank.K_min,
                       window=min(int(window), int(skill.s.shape[0])))


def skill_reference(p: SkillParams, es: SkillState, t):
    """The corrected skill at time ``t`` [s]: ``(u, xi (6,), xi_dot (6,) [per s], sigma2 (6,))``
    with ``u = t / duration`` clipped to [0, 1] and ``sigma2`` the learned variance (eq. 15)."""
    u = jnp.clip(t / p.duration, 0.0, 1.0)
    xi, dxi = kmp.predict_diag_local(p.kmp, es.s, es.mu, es.var, u, p.window)
    moving = (t < p.duration).astype(xi.dtype)
    grid = jnp.linspace(0.0, 1.0, p.kmp_var.shape[0])
    sigma2 = jax.vmap(lambda v: jnp.interp(u, grid, v), in_axes=1)(p.kmp_var)
    return u, xi, moving * dxi / p.duration, sigma2


def with_via_points(p: SkillParams, es: SkillState, trigger, xi_now, u) -> SkillState:
    """Eq. 17 per DoF: where ``trigger (6,)`` is set, the slot nearest ``u`` of that DoF's KMP takes
    the input ``u``, the mean ``xi_now`` and the variance ``gamma``; the other DoFs are untouched."""
    n = jnp.clip(jnp.round(u * (es.s.shape[0] - 1)).astype(jnp.int32), 0, es.s.shape[0] - 1)
    put = lambda a, v: a.at[n].set(jnp.where(trigger, v, a[n]))
    return es.replace(s=put(es.s, u), mu=put(es.mu, xi_now), var=put(es.var, p.gamma), via=put(es.via, True))


def _skill_command(es: SkillState, xi, dxi, K):
    quat = quaternion.exp_at(es.quat0, xi[3:])
    return impedance.impedance_ref(xi[:3], quat, jnp.diag(K[:3]), jnp.diag(K[3:]), vel=dxi)


def skill_tank_step(p: SkillParams, es: SkillState, plan, obs, wrench, t_plan, key):
    """Algorithm 1 on the skill (rollout executor, ``ParamFn(skill_tank_step, params)``): the KMP
    reference and its rate (feed-forward twist; for the rotation the rate of the chart
    coordinates, which equals the angular velocity to first order in the chart's small angles),
    the DoF tanks with ``P_d`` from the learned variance (eqs. 14-15), the stiffness of eq. 16 and
    a via-point per DoF at ``h_m >= h_th`` (eq. 17). Logs ``aux``: ``E``, ``h``, ``K``, ``P_d``,
    ``trigger`` (6,)."""
    r = obs.robot
    u, xi, dxi, sigma2 = skill_reference(p, es, obs.time)
    tank, out = energy_tank.step(p.tank, es.tank, energy_tank.Inputs(xdot=r.tcp_vel, F_e=wrench, sigma2=sigma2))
    trig = out.trigger & out.valid
    es = with_via_points(p, es.replace(tank=tank), trig, pose_xi(r.tcp_pos, r.tcp_quat, es.quat0), u)
    aux = {"E": out.E, "h": out.h, "K": out.K, "P_d": energy_tank.dissipation(p.tank, sigma2), "trigger": trig}
    return es, _skill_command(es, xi, dxi, out.K), aux


def skill_threshold_step(p: SkillParams, es: SkillState, plan, obs, wrench, t_plan, key):
    """The force-threshold baseline on the skill: DoF ``m`` is corrected while ``|F_e,m| > F_th,m``
    (stiffness ``K_min`` there, else ``K_P``), with the same via-points. A non-finite wrench
    triggers nothing. Logs ``aux``: ``K``, ``trigger``."""
    r = obs.robot
    u, xi, dxi, _ = skill_reference(p, es, obs.time)
    ok = jnp.isfinite(wrench)
    trig = ok & (jnp.abs(jnp.where(ok, wrench, 0.0)) > p.F_th)
    K = jnp.where(trig, p.K_min, p.K_P)
    es = with_via_points(p, es, trig, pose_xi(r.tcp_pos, r.tcp_quat, es.quat0), u)
    return es, _skill_command(es, xi, dxi, K), {"K": K, "trigger": trig}


def skill_plain_step(p: SkillParams, es: SkillState, plan, obs, wrench, t_plan, key):
    """No correction: the learned skill at stiffness ``K_P``, whatever anyone does. Logs ``aux``: ``K``, ``trigger``."""
    _, xi, dxi, _ = skill_reference(p, es, obs.time)
    return es, _skill_command(es, xi, dxi, p.K_P), {"K": p.K_P, "trigger": jnp.zeros(6, bool)}
