"""Closed-loop execution of GIPD, its curriculum replays and the DP baseline (GIPD Sec. III-E).

Everything here plugs into :func:`cmpjax.sim.rollout.rollout`:

* a **policy function** runs at the policy rate (10 Hz) on the policy observation
  ``task.observe(obs)`` only (never the wrench) and returns a :class:`Nominal`: the nominal
  command densely evaluated at the control-rate timestamps of the coming policy step, plus the
  timing predictions ``A`` (admittance required) and ``Z`` (complete);
* the **executor function** runs at the control rate: it picks the nominal of this tick and passes
  it with the sensed wrench through the gated directional admittance executor
  (:mod:`cmpjax.control.admittance`, GIPD eqs. 19-23) to the Cartesian impedance reference.

Three policies share that executor: :func:`replay_policy` (direct replay of a demonstration's
pose, stiffness and direction, optionally gated by a frozen timing model: the curriculum),
:func:`gipd_policy` (diffusion sample -> GIP -> control-rate decode) and :func:`dp_policy`
(Diffusion Policy pose chunks, fixed stiffness, never gated). Each plan runs for ``execute``
policy steps (Diffusion Policy's action horizon); the next plan's boundary state is its nominal at
that instant, so consecutive primitives join smoothly (pose C1; stiffness and direction C0 by
default: see :func:`_next_boundary`), and the network sees that boundary against the measured TCP
(:func:`cmpjax.methods.gipd.policy.boundary_features`: the chain's feedback).
"""
from __future__ import annotations

import functools
from typing import Callable

import jax
import jax.numpy as jnp
from flax import struct

from cmpjax.control import admittance, impedance
from cmpjax.geometry import quaternion as quat
from cmpjax.geometry import spd
from cmpjax.methods.gipd import curriculum
from cmpjax.methods.gipd import policy as gpolicy
from cmpjax.primitives import gip
from cmpjax.sim.rollout import ParamFn


@struct.dataclass
class Nominal:
    """Nominal command for the ``S`` control ticks of one policy step (one world).

    ``p (S, 3)`` m, ``q (S, 4)`` wxyz, ``K (S, 3, 3)`` N/m, ``n (S, 3)`` interaction direction,
    ``A ()``, ``Z ()`` timing probabilities, ``eligible ()`` phase eligibility (bool)."""

    p: jnp.ndarray
    q: jnp.ndarray
    K: jnp.ndarray
    n: jnp.ndarray
    A: jnp.ndarray
    Z: jnp.ndarray
    eligible: jnp.ndarray


@struct.dataclass
class Demo:
    """A demonstration at the control rate (one world): ``p (T, 3)``, ``q (T, 4)``, ``K (T, 3, 3)``,
    ``n (T, 3)`` (pose from the recording, stiffness and direction from the GIPD labels)."""

    p: jnp.ndarray
    q: jnp.ndarray
    K: jnp.ndarray
    n: jnp.ndarray


@struct.dataclass
class BoundaryState:
    """Policy state of the diffusion policies: ``frame ()`` policy steps so far, ``hist (h_o, D)``
    observation history (oldest first), ``b`` the boundary :class:`~cmpjax.primitives.gip.GIPBoundary`
    for the next plan (the current plan's nominal at its end), and the current plan at the control
    rate for its ``S = execute ticks`` ticks: ``p (S, 3)``, ``q (S, 4)``, ``K (S, 3, 3)`` N/m, ``n (S, 3)``."""

    frame: jnp.ndarray
    hist: jnp.ndarray
    b: gip.GIPBoundary
    p: jnp.ndarray
    q: jnp.ndarray
    K: jnp.ndarray
    n: jnp.ndarray


@struct.dataclass
class ReplayState:
    """Policy state of :func:`replay_policy`: ``frame ()``, ``hist (h_o, D)`` and the world's ``demo``."""

    frame: jnp.ndarray
    hist: jnp.ndarray
    demo: Demo


def push_history(frame, hist, o):
    """Append observation ``o (D,)`` to ``hist (h_o, D)``; the first frame fills the history with it
    (GIPD eq. 2 with first-frame padding, as :func:`curriculum.history_windows`)."""
    rolled = jnp.concatenate([hist[1:], o[None]], axis=0)
    return jnp.where(frame == 0, jnp.broadcast_to(o, hist.shape), rolled)


def _timing(a_model, z_model, hist, dtype):
    A = jnp.zeros((), dtype) if a_model is None else curriculum.predict_proba(a_model, hist).astype(dtype)
    Z = jnp.zeros((), dtype) if z_model is None else curriculum.predict_proba(z_model, hist).astype(dtype)
    return A, Z


def make_executor(params: admittance.Params, k_rot: float, control_dt: float) -> tuple[Callable, Callable]:
    """``(init, executor_fn)`` for :func:`cmpjax.sim.rollout.rollout`.

    ``executor_fn(state, plan: Nominal, obs, wrench, t_plan, key) -> (state, ImpedanceRef, aux)``
    takes the nominal of tick ``round(t_plan / control_dt)``, runs the admittance executor on the
    sensed base-frame wrench and commands ``p_d = p0 + rho n`` with the nominal stiffness
    (GIPD eqs. 19-23). ``aux`` logs ``gate``, ``rho``, ``f_c``, ``n``, ``A``, ``Z`` and ``p0``.
    """
    K_rot = k_rot * jnp.eye(3)

    def init():
        return admittance.init(params)

    def executor_fn(state, plan: Nominal, obs, wrench, t_plan, key):
        del obs, key
        S = plan.p.shape[0]
        i = jnp.clip(jnp.round(t_plan / control_dt).astype(jnp.int32), 0, S - 1)
        inputs = admittance.make_inputs(plan.p[i], plan.q[i], plan.K[i], plan.n[i], plan.A, plan.Z,
                                        wrench, control_dt, eligible=plan.eligible)
        state, out = admittance.step(params, state, inputs)
        ref = impedance.impedance_ref(out.p_d, out.q_d, out.K_d, K_rot)
        aux = dict(gate=out.gate, rho=out.rho, f_c=out.f_c, n=out.n, A=plan.A, Z=plan.Z, p0=plan.p[i])
        return state, ref, aux

    return init, executor_fn


# ------------------------------------------------------------------------------------------------
# Direct replay (+ curriculum gating)
# ------------------------------------------------------------------------------------------------
def replay_policy(task, ticks: int, a_model=None, z_model=None) -> Callable:
    """Policy function replaying the world's :class:`Demo` (in :class:`ReplayState`).

    Without ``a_model`` this is GIPD's direct replay "using its pose, interaction direction and
    stiffness" (Sec. IV-A; A = 0, no correction). With a frozen timing model it is a curriculum
    rollout: the model's ``A`` gates the directional correction along the demonstrated ``n``.
    """

    def policy_fn(ps: ReplayState, obs, key):
        del key
        o = task.observe(obs)
        hist = push_history(ps.frame, ps.hist, o)
        T = ps.demo.p.shape[0]
        idx = jnp.clip(ps.frame * ticks + jnp.arange(ticks), 0, T - 1)
        A, Z = _timing(a_model, z_model, hist, o.dtype)
        d = ps.demo
        plan = Nominal(p=d.p[idx], q=d.q[idx], K=d.K[idx], n=d.n[idx], A=A, Z=Z,
                       eligible=jnp.asarray(True))
        return ps.replace(frame=ps.frame + 1, hist=hist), plan

    return policy_fn


# ------------------------------------------------------------------------------------------------
# GIPD and DP
# ------------------------------------------------------------------------------------------------
def initial_boundary(obs, K0, n0) -> gip.GIPBoundary:
    """Boundary at the episode start: the measured TCP pose at rest, stiffness ``K0``, direction ``n0``."""
    return gip.boundary(obs.robot.tcp_pos, obs.robot.tcp_quat, K0, n0)


def init_boundary_state(h_o: int, obs_dim: int, K0, n0, span: int) -> BoundaryState:
    """Initial (unbatched) :class:`BoundaryState` with a plan buffer of ``span`` control ticks (the
    policy's ``execute`` steps times the ticks per step); the boundary and plan are replaced at the
    first call."""
    b = gip.boundary(jnp.zeros(3), jnp.array([1.0, 0, 0, 0]), K0, n0)
    return BoundaryState(frame=jnp.asarray(0, jnp.int32), hist=jnp.zeros((h_o, obs_dim)), b=b,
                         p=jnp.zeros((span, 3)), q=jnp.broadcast_to(b.q, (span, 4)),
                         K=jnp.broadcast_to(b.K, (span, 3, 3)), n=jnp.broadcast_to(b.n, (span, 3)))


def check_execute(execute: int, horizon: int) -> int:
    """``execute`` policy steps of a ``horizon``-step plan run before the next plan: ``1 <= execute < horizon``."""
    execute = int(execute)
    if not 1 <= execute < int(horizon):
        raise ValueError(f"execute must be in [1, horizon - 1] = [1, {int(horizon) - 1}] policy steps, got {execute}")
    return execute


def _advance(ps: BoundaryState, hist, new: BoundaryState, execute: int, ticks: int, A, Z, eligible):
    """The next state and this step's :class:`Nominal`: a new plan (``new``'s boundary and buffers)
    every ``execute`` policy steps, else the stored one; the nominal is the plan's segment of this
    step (``ticks`` control ticks). Worlds replan together, so the select costs no divergence."""
    j = ps.frame % execute
    keep = jax.tree_util.tree_map(lambda a, b: jnp.where(j == 0, a, b), new, ps)
    seg = lambda x: jax.lax.dynamic_slice_in_dim(x, j * ticks, ticks, axis=0)
    plan = Nominal(p=seg(keep.p), q=seg(keep.q), K=seg(keep.K), n=seg(keep.n), A=A, Z=Z, eligible=eligible)
    return keep.replace(frame=ps.frame + 1, hist=hist), plan


def _next_boundary(p, q, K, n, dt, rates: str = "pose") -> gip.GIPBoundary:
    """Boundary of the next plan from the last two control-rate samples ``(..., 2, ·)`` of this one.

    The pose always carries its finite-difference rates (``pdot``, ``omega``: the motion joins C1).
    ``rates="pose"`` (default) passes only the values of the stiffness and direction
    (``Kdot = ndot = 0``: C0); ``"all"`` their finite-difference rates too.

    Why the default: a sampled plan's ``K`` and ``n`` end rates lie far outside the smooth labelled
    rates of the training boundaries, and the network, conditioned on them, predicted the pivot
    phase during BoxFlip's approach; on MCB, whose interaction direction really turns with the
    lever, ``"all"`` did better (measurements: docs/results/gipd_boxflip.md).
    """
    omega = quat.log_at(q[-2], q[-1]) / dt
    Kdot, ndot = ((K[-1] - K[-2]) / dt, (n[-1] - n[-2]) / dt) if rates == "all" else (None, None)
    return gip.boundary(p[-1], q[-1], K[-1], n[-1], pdot=(p[-1] - p[-2]) / dt, omega=omega, Kdot=Kdot, ndot=ndot)


def gipd_policy(task, policy: gpolicy.Policy, a_model, z_model, ticks: int, control_dt: float,
                steps: int | None = None, k_bounds: tuple[float, float] | None = None,
                anchor: str = "reference", execute: int = 1) -> ParamFn:
    """GIPD policy function: every ``execute`` policy steps, sample a nominal GIP from the observation
    history and the boundary (eqs. 1-3, 12-15; the network also sees the boundary against the
    measured TCP: :func:`cmpjax.methods.gipd.policy.boundary_features`), refit it exactly (it lies in
    the decoder's span) and decode it at the control-rate timestamps of the next ``execute`` policy
    steps (``execute ticks + 1`` samples; the last one is the next boundary, with the rates of
    ``policy.config.chain_rates``: :func:`_next_boundary`). The timing models ``A, Z`` run every
    policy step.

    The GIP's stiffness channel is in units of ``policy.config.k_ref`` N/m (the AIRM loss is
    scale-invariant; the scaling keeps the tangent coordinates O(1)); the command is ``k_ref K``.
    ``k_bounds = (lo, hi)`` N/m clips the commanded stiffness's eigenvalues into that range
    (``spd.clip_spd``; axes kept), e.g. the range its labels span; the plan chain (next boundary)
    keeps the sampled value. ``anchor``: where each new plan starts, ``"reference"`` (the previous
    plan's end: a continuous command) or ``"measured"`` (the measured TCP pose, with the previous
    plan's rates, K and n). Returned as a :class:`ParamFn` bound to ``(policy, a_model, z_model)``:
    other checkpoints reuse the compile."""
    check_anchor(anchor)
    execute = check_execute(execute, policy.config.horizon)
    if k_bounds is not None:
        lo, hi = (float(k) for k in k_bounds)
        if not 0.0 < lo <= hi:
            raise ValueError(f"k_bounds must satisfy 0 < lo <= hi, got {k_bounds!r}")
        k_bounds = (lo, hi)
    return ParamFn(_gipd_step(task, int(ticks), float(control_dt), float(policy.config.k_ref), steps,
                              policy.config.chain_rates, k_bounds, anchor, execute), (policy, a_model, z_model))


ANCHORS = ("reference", "measured")


def check_anchor(anchor: str, name: str = "anchor") -> None:
    """Raise ``ValueError`` naming ``name`` unless ``anchor`` is one of :data:`ANCHORS`."""
    if anchor not in ANCHORS:
        raise ValueError(f"{name} must be one of {ANCHORS}, got {anchor!r}")


@functools.lru_cache(maxsize=64)
def _gipd_step(task, ticks, control_dt, k_ref, steps, chain_rates, k_bounds, anchor, execute) -> Callable:
    span = execute * ticks
    fine = jnp.arange(span + 1, dtype=jnp.float32) * control_dt

    def policy_fn(params, ps: BoundaryState, obs, key):
        policy, a_model, z_model = params
        cfg = policy.config
        o = task.observe(obs)
        hist = push_history(ps.frame, ps.hist, o)
        b0 = initial_boundary(obs, ps.b.K, ps.b.n)
        b = jax.tree_util.tree_map(lambda x, y: jnp.where(ps.frame == 0, x, y), b0, ps.b)
        if anchor == "measured":
            b = b.replace(p=b0.p, q=b0.q)
        traj = gpolicy.sample(policy, hist, b, key, steps=steps, tcp_p=obs.robot.tcp_pos, tcp_q=obs.robot.tcp_quat)
        theta = gip.fit(traj, b, jnp.asarray(cfg.times, jnp.float32), cfg.gip)
        dense = gip.decode(theta, b, fine, cfg.gip)
        K = k_ref * dense.K[:span]
        K = K if k_bounds is None else spd.clip_spd(K, *k_bounds)
        nb = _next_boundary(dense.p[-2:], dense.q[-2:], dense.K[-2:], dense.n[-2:], control_dt, chain_rates)
        new = ps.replace(b=nb, p=dense.p[:span], q=dense.q[:span], K=K, n=dense.n[:span])
        A, Z = _timing(a_model, z_model, hist, o.dtype)
        return _advance(ps, hist, new, execute, ticks, A, Z, jnp.asarray(True))

    return policy_fn


def dp_policy(task, policy: gpolicy.Policy, ticks: int, control_dt: float, stiffness: float,
              steps: int | None = None, execute: int = 1) -> ParamFn:
    """Diffusion Policy baseline: every ``execute`` policy steps, sample a Cartesian pose chunk (no
    geometric decoding) and execute its first ``execute`` segments linearly interpolated (slerp) at
    the control rate (Diffusion Policy's action horizon: 8 of 16), with a fixed isotropic stiffness
    and no force coupling (A = 0). A :class:`ParamFn` bound to ``policy``."""
    execute = check_execute(execute, policy.config.horizon)
    return ParamFn(_dp_step(task, int(ticks), float(control_dt), float(stiffness), float(policy.config.k_ref), steps,
                            execute), policy)


@functools.lru_cache(maxsize=64)
def _dp_step(task, ticks, control_dt, stiffness, k_ref, steps, execute) -> Callable:
    K = stiffness * jnp.eye(3)
    span = execute * ticks
    tick = jnp.arange(span + 1)
    i0 = tick // ticks
    w = (tick % ticks).astype(jnp.float32) / ticks

    def policy_fn(policy, ps: BoundaryState, obs, key):
        o = task.observe(obs)
        hist = push_history(ps.frame, ps.hist, o)
        b0 = initial_boundary(obs, K / k_ref, ps.b.n)    # the boundary in the policy's units, like training's
        b = jax.tree_util.tree_map(lambda x, y: jnp.where(ps.frame == 0, x, y), b0, ps.b)
        traj = gpolicy.sample(policy, hist, b, key, steps=steps, tcp_p=obs.robot.tcp_pos, tcp_q=obs.robot.tcp_quat)
        i1 = jnp.minimum(i0 + 1, traj.p.shape[0] - 1)
        p = traj.p[i0] + w[:, None] * (traj.p[i1] - traj.p[i0])
        q = quat.slerp(traj.q[i0], traj.q[i1], w)
        Ks = jnp.broadcast_to(K, (span, 3, 3))
        n = jnp.broadcast_to(b.n, (span + 1, 3))
        nb = _next_boundary(p[-2:], q[-2:], jnp.broadcast_to(b.K, (2, 3, 3)), n[-2:], control_dt)
        new = ps.replace(b=nb, p=p[:span], q=q[:span], K=Ks, n=n[:span])
        zero = jnp.zeros((), p.dtype)
        return _advance(ps, hist, new, execute, ticks, zero, zero, jnp.asarray(False))

    return policy_fn
