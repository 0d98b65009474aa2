"""Task-conditioned directional admittance executor (GIPD Sec. III-E, eqs. 19-23).

The executor deforms the nominal GIP position only along the predicted interaction direction:
``p_d = p0 + rho n`` (eq. 20). ``rho`` is a scalar, acceleration- and displacement-limited state
(eq. 23) driven by the mode velocity of eq. 22 from the reaction force projected on ``n`` (eq. 19),
while a supervisory gate (eq. 21) enables it. Orientation and stiffness pass through unchanged.

Optax-style: ``init(params) -> State`` and ``step(params, state, inputs) -> (State, Outputs)``;
``step`` is pure and ``lax.scan``-able at the control rate (:func:`run` does the scan), and every
field of :class:`Params` is an array leaf so parameter sweeps vmap.

Conventions (reconstruction where the paper is silent, every constant in :class:`Params`):

* ``wrench`` is the calibrated base-frame wrench the environment exerts on the tool, ``[f (N); tau
  (Nm)]``. With ``n`` signed into the surface / toward progress, ``f_c = max(0, -f.n)`` is support
  compression / resistance (eq. 19).
* Hysteresis H_A (papers/README): ``A_bar`` switches on after ``n_on`` consecutive ticks with
  ``A > a_on`` and off after ``n_off`` consecutive ticks with ``A < a_off`` (``a_off < a_on``).
  H_Z latches after ``z_dwell`` consecutive ticks with ``Z > z_on``; the latch never clears
  (``Z_bar = max_j H_Z(Z_j)``, eq. 21). Counters are in control ticks. NaN A/Z count as low.
* Direction validity ``d``: ``n_hat`` finite with ``|n_hat| >= n_min_norm`` and within
  ``max_dir_change`` (rad per tick) of the last accepted direction. A rejected direction keeps the
  last accepted one for the command (so ``c`` never jumps); once the correction has been released
  below ``rho_reanchor`` any finite direction is accepted again (re-anchoring after replanning);
  the residual correction is then projected on the new axis, so the command moves by at most
  ``rho_reanchor``.
* Safety/freshness ``s``: the wrench is finite, flagged valid, no older than ``max_age`` seconds, the
  force orthogonal to ``n`` is at most ``f_lat_max`` and the torque norm at most ``tau_max``.
* Outside the active gate the correction is released smoothly toward zero with time constant
  ``tau_release`` (and the braking envelope below); brief A dropouts are bridged by the ``n_off``
  hysteresis. The target velocity is also clipped to a braking envelope ``|v*| <~
  sqrt(2 a_max d)`` (discrete-time corrected) where ``d`` is the distance to ``+-rho_max`` (or, when
  releasing, to zero), so ``rho`` reaches its limits without overshoot, the realised acceleration
  of the command stays within ``a_max`` and the eq. 23 clip is only a backstop.
* Once ``Z_bar`` latches the executor stops (``v = 0``) and holds the last issued command (pose and
  stiffness) forever: "a latched Z terminates the task and holds the final safe command". A
  non-finite nominal command is also answered by holding the last command.
* Invalid data never produce NaN in the outputs; invalid ``dt`` (non-finite or <= 0) freezes the state.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from cmpjax._checks import positive, trailing

SEARCH = 0  # mu = search: n = s, inward motion while support is lost (eq. 22, 2nd case)
PROGRESS = 1  # mu = progress: n = m, speed rises with resistance (eq. 22, 3rd case)
_MODES = {"search": SEARCH, "progress": PROGRESS}
_EPS = 1e-9
_CNT_CAP = 2 ** 30


@struct.dataclass
class Params:
    """Executor hyperparameters (all array leaves, vmappable). Build with :func:`make_params`.

    Units: velocities m/s, forces N, torques Nm, ``a_max`` m/s^2, ``rho_max``/``rho_reanchor`` m,
    ``max_dir_change`` rad per tick, ``max_age``/``tau_release`` s, ``n_*``/``z_dwell`` ticks.
    """
    mode: jnp.ndarray
    v_ret: jnp.ndarray
    v_search: jnp.ndarray
    v_min: jnp.ndarray
    v_max: jnp.ndarray
    f_s: jnp.ndarray
    f_over: jnp.ndarray
    f_loss: jnp.ndarray
    a_max: jnp.ndarray
    rho_max: jnp.ndarray
    a_on: jnp.ndarray
    a_off: jnp.ndarray
    n_on: jnp.ndarray
    n_off: jnp.ndarray
    z_on: jnp.ndarray
    z_dwell: jnp.ndarray
    n_min_norm: jnp.ndarray
    max_dir_change: jnp.ndarray
    rho_reanchor: jnp.ndarray
    f_lat_max: jnp.ndarray
    tau_max: jnp.ndarray
    max_age: jnp.ndarray
    tau_release: jnp.ndarray


DEFAULTS = dict(
    v_ret=0.02, v_search=0.05, v_min=0.0, v_max=0.05, f_s=5.0, f_over=30.0, f_loss=2.0,
    a_max=0.5, rho_max=0.03, a_on=0.6, a_off=0.4, n_on=5, n_off=20, z_on=0.8, z_dwell=10,
    n_min_norm=0.5, max_dir_change=0.05, rho_reanchor=1e-4, f_lat_max=60.0, tau_max=10.0,
    max_age=0.02, tau_release=0.2)
_INT_FIELDS = ("mode", "n_on", "n_off", "z_dwell")


def make_params(mode: str = "search", **overrides) -> Params:
    """Validated :class:`Params` with the defaults above (reconstructions: the paper gives none).

    Args:
      mode: ``"search"`` (contact axis s, e.g. BoxFlip) or ``"progress"`` (motion axis m, MCB/LEGO).
      overrides: any field of :class:`Params` (host scalars).
    Raises:
      ValueError: unknown mode/field, a non-positive limit, ``a_off >= a_on``, ``f_loss >= f_over``,
        ``v_min > v_max``.
    """
    if mode not in _MODES:
        raise ValueError(f"mode must be one of {sorted(_MODES)}, got {mode!r}")
    unknown = set(overrides) - set(DEFAULTS)
    if unknown:
        raise ValueError(f"unknown executor parameters {sorted(unknown)}")
    cfg = {**DEFAULTS, **overrides}
    for name in ("v_ret", "f_s", "f_over", "a_max", "rho_max", "n_on", "n_off", "z_dwell",
                 "n_min_norm", "max_dir_change", "f_lat_max", "tau_max", "max_age", "tau_release"):
        positive(name, cfg[name])
    if not cfg["a_off"] < cfg["a_on"]:
        raise ValueError(f"a_off must be < a_on, got a_off={cfg['a_off']!r}, a_on={cfg['a_on']!r}")
    if not cfg["f_loss"] < cfg["f_over"]:
        raise ValueError(f"f_loss must be < f_over, got {cfg['f_loss']!r} >= {cfg['f_over']!r}")
    if not 0.0 <= cfg["v_min"] <= cfg["v_max"]:
        raise ValueError(f"need 0 <= v_min <= v_max, got {cfg['v_min']!r}, {cfg['v_max']!r}")
    if cfg["v_search"] < 0 or cfg["rho_reanchor"] < 0:
        raise ValueError("v_search and rho_reanchor must be >= 0")
    cfg["mode"] = _MODES[mode]
    return Params(**{k: jnp.asarray(v, jnp.int32 if k in _INT_FIELDS else jnp.result_type(float))
                     for k, v in cfg.items()})


@struct.dataclass
class State:
    """Executor state. ``rho`` (m) and ``v`` (m/s) are the eq. 23 scalars; ``a_bar``/``z_bar`` the
    filtered gates with their tick counters; ``n_ref`` (3,) the last accepted direction; ``p_last``
    (3,), ``q_last`` (4,), ``K_last`` (3, 3) the last issued command (held after completion)."""
    rho: jnp.ndarray
    v: jnp.ndarray
    a_bar: jnp.ndarray
    cnt_above: jnp.ndarray
    cnt_below: jnp.ndarray
    z_bar: jnp.ndarray
    cnt_z: jnp.ndarray
    n_ref: jnp.ndarray
    has_ref: jnp.ndarray
    p_last: jnp.ndarray
    q_last: jnp.ndarray
    K_last: jnp.ndarray
    has_last: jnp.ndarray


@struct.dataclass
class Inputs:
    """One control tick. ``p0`` (3,) m, ``q0`` (4,) wxyz, ``K0`` (3, 3) N/m: the nominal GIP
    command at this control timestamp; ``n_hat`` (3,) predicted direction (any norm); ``A``, ``Z``
    predicted probabilities; ``eligible`` phase eligibility e_i (bool); ``wrench`` (6,) base-frame
    [N, Nm] on the tool; ``wrench_age`` s since the wrench was measured; ``wrench_valid`` bool;
    ``dt`` s since the previous tick."""
    p0: jnp.ndarray
    q0: jnp.ndarray
    K0: jnp.ndarray
    n_hat: jnp.ndarray
    A: jnp.ndarray
    Z: jnp.ndarray
    eligible: jnp.ndarray
    wrench: jnp.ndarray
    wrench_age: jnp.ndarray
    wrench_valid: jnp.ndarray
    dt: jnp.ndarray


@struct.dataclass
class Outputs:
    """Command and diagnostics. ``p_d`` (3,), ``q_d`` (4,), ``K_d`` (3, 3): the command for the
    impedance controller; ``c`` (3,) = rho n (eq. 20); ``n`` (3,) the direction used; ``rho``, ``v``,
    ``v_star`` (eq. 22 target after limits), ``f_c`` (eq. 19), ``gate`` (eq. 21, float 0/1); flags:
    ``a_bar``, ``z_bar``, ``dir_valid`` (d), ``safe`` (s), ``fresh`` (wrench usable), ``retreat``
    (f_c >= f_over), ``holding`` (last command held), ``command_valid`` (False only if no finite
    command was ever available; the command is then zeros)."""
    p_d: jnp.ndarray
    q_d: jnp.ndarray
    K_d: jnp.ndarray
    c: jnp.ndarray
    n: jnp.ndarray
    rho: jnp.ndarray
    v: jnp.ndarray
    v_star: jnp.ndarray
    f_c: jnp.ndarray
    gate: jnp.ndarray
    a_bar: jnp.ndarray
    z_bar: jnp.ndarray
    dir_valid: jnp.ndarray
    safe: jnp.ndarray
    fresh: jnp.ndarray
    retreat: jnp.ndarray
    holding: jnp.ndarray
    command_valid: jnp.ndarray


def init(params: Params, dtype=None) -> State:
    """Zero correction, gates off, no accepted direction and no command yet."""
    del params
    dt = jnp.result_type(float) if dtype is None else dtype
    z, i, f = jnp.zeros((), dt), jnp.zeros((), jnp.int32), jnp.zeros((), bool)
    return State(rho=z, v=z, a_bar=f, cnt_above=i, cnt_below=i, z_bar=f, cnt_z=i,
                 n_ref=jnp.array([0.0, 0.0, 1.0], dt), has_ref=f, p_last=jnp.zeros(3, dt),
                 q_last=jnp.array([1.0, 0.0, 0.0, 0.0], dt), K_last=jnp.zeros((3, 3), dt), has_last=f)


def make_inputs(p0, q0, K0, n_hat, A, Z, wrench, dt, eligible=True, wrench_age=0.0,
                wrench_valid=True) -> Inputs:
    """Build :class:`Inputs`, checking trailing shapes (``(..., 3)``, ``(..., 4)``, ``(..., 3, 3)``,
    ``(..., 6)``). Leading axes (time for :func:`run`, worlds for vmap) are kept."""
    p0 = trailing("p0", p0, (3,))
    lead = p0.shape[:-1]
    b = lambda x, dt=None: jnp.broadcast_to(jnp.asarray(x, dt), lead)
    return Inputs(p0=p0, q0=jnp.broadcast_to(trailing("q0", q0, (4,)), lead + (4,)),
                  K0=jnp.broadcast_to(trailing("K0", K0, (3, 3)), lead + (3, 3)),
                  n_hat=jnp.broadcast_to(trailing("n_hat", n_hat, (3,)), lead + (3,)),
                  A=b(A, p0.dtype), Z=b(Z, p0.dtype), eligible=b(eligible, bool),
                  wrench=jnp.broadcast_to(trailing("wrench", wrench, (6,)), lead + (6,)),
                  wrench_age=b(wrench_age, p0.dtype), wrench_valid=b(wrench_valid, bool),
                  dt=b(dt, p0.dtype))


def _safe_sqrt(x):
    pos = x > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, x, 1.0)), 0.0)


def _safe_norm(x):
    sq = jnp.sum(x * x, axis=-1)
    return _safe_sqrt(sq)


def _brake_speed(a_max, dist, dt):
    """Largest speed from which eq. 23 stops within ``dist`` (discrete-time braking envelope).

    Continuous ``sqrt(2 a d)`` corrected for the per-tick integration: solves
    ``v^2 / (2 a) + 1.5 v dt = d`` (reconstruction), 0 at ``d <= 0``.
    """
    b = 1.5 * a_max * dt
    return jnp.maximum(_safe_sqrt(b * b + 2.0 * a_max * jnp.maximum(dist, 0.0)) - b, 0.0)


def _finite(x):
    return jnp.all(jnp.isfinite(x))


def mode_velocity(params: Params, f_c):
    """Target correction velocity of GIPD eq. 22 for an active gate (m/s).

    Retreat ``-v_ret`` when ``f_c >= f_over``; else search: ``v_search * [f_c < f_loss]``, or
    progress: ``v_min + (v_max - v_min) f_c / (f_s + f_c)``, selected by ``params.mode``.
    """
    v_search = params.v_search * (f_c < params.f_loss)
    v_progress = params.v_min + (params.v_max - params.v_min) * f_c / (params.f_s + f_c)
    v_mode = jnp.where(params.mode == PROGRESS, v_progress, v_search)
    return jnp.where(f_c >= params.f_over, -params.v_ret, v_mode)


def step(params: Params, state: State, inputs: Inputs):
    """One control tick of the gated directional admittance (GIPD eqs. 19-23). See module doc.

    Returns ``(State, Outputs)`` for a single world; vmap for batches, :func:`run` scans over time.
    """
    fdt = state.rho.dtype
    dt = jnp.asarray(inputs.dt, fdt)
    dt_ok = jnp.isfinite(dt) & (dt > 0)
    dt = jnp.where(dt_ok, dt, 0.0)

    # eq. 19: normalisation and signed-direction validation.
    n_hat = jnp.asarray(inputs.n_hat, fdt)
    n_fin = _finite(n_hat)
    n_hat = jnp.where(n_fin, n_hat, 0.0)
    n_norm = _safe_norm(n_hat)
    # eq. 19 divides by |n_hat| + eps; a valid direction has |n_hat| >= n_min_norm > 0, so divide
    # exactly (double-where) to keep n unit-norm and c = rho n exactly along it.
    n_unit = n_hat / jnp.where(n_norm > 0, n_norm, 1.0)
    cross = jnp.cross(n_unit, state.n_ref)
    angle = jnp.arctan2(_safe_norm(cross), jnp.dot(n_unit, state.n_ref))
    reanchor = (~state.has_ref) | (jnp.abs(state.rho) <= params.rho_reanchor)
    dir_valid = n_fin & (n_norm >= params.n_min_norm) & ((angle <= params.max_dir_change) | reanchor)
    n = jnp.where(dir_valid, n_unit, state.n_ref)
    has_ref = state.has_ref | dir_valid
    # On re-anchoring keep the residual correction's projection on the new axis, so the command
    # moves by at most |rho| sin(angle) <= rho_reanchor (a sign flip of n leaves c unchanged).
    proj = jnp.where(dir_valid & state.has_ref & (angle > params.max_dir_change), jnp.dot(n, state.n_ref), 1.0)
    rho, v_prev = state.rho * proj, state.v * proj

    # Wrench: freshness, projection (eq. 19) and lateral / torque limits.
    w = jnp.asarray(inputs.wrench, fdt)
    w_fin = _finite(w)
    w = jnp.where(w_fin, w, 0.0)
    age = jnp.asarray(inputs.wrench_age, fdt)
    fresh = w_fin & jnp.asarray(inputs.wrench_valid, bool) & jnp.isfinite(age) & (age <= params.max_age)
    f, tau = w[:3], w[3:]
    f_n = jnp.dot(f, n)
    f_c = jnp.where(fresh, jnp.maximum(0.0, -f_n), 0.0)
    f_lat = _safe_norm(f - f_n * n)
    safe = fresh & (f_lat <= params.f_lat_max) & (_safe_norm(tau) <= params.tau_max)

    # H_A: on after n_on ticks above a_on, off after n_off ticks below a_off.
    A = jnp.asarray(inputs.A, fdt)
    A = jnp.where(jnp.isfinite(A), A, 0.0)
    cnt_above = jnp.where(A > params.a_on, jnp.minimum(state.cnt_above + 1, _CNT_CAP), 0)
    cnt_below = jnp.where(A < params.a_off, jnp.minimum(state.cnt_below + 1, _CNT_CAP), 0)
    a_bar = jnp.where(state.a_bar, cnt_below < params.n_off, cnt_above >= params.n_on)
    # H_Z with latch (eq. 21, Z_bar = max_j H_Z(Z_j)).
    Z = jnp.asarray(inputs.Z, fdt)
    Z = jnp.where(jnp.isfinite(Z), Z, 0.0)
    cnt_z = jnp.where(Z > params.z_on, jnp.minimum(state.cnt_z + 1, _CNT_CAP), 0)
    z_bar = state.z_bar | (cnt_z >= params.z_dwell)

    p0 = jnp.asarray(inputs.p0, fdt)
    q0 = jnp.asarray(inputs.q0, fdt)
    K0 = jnp.asarray(inputs.K0, fdt)
    q_norm = _safe_norm(q0)
    nominal_ok = _finite(p0) & _finite(q0) & _finite(K0) & (q_norm > _EPS)

    # eq. 21 gate.
    gate = a_bar & (~z_bar) & jnp.asarray(inputs.eligible, bool) & dir_valid & safe & nominal_ok

    # eq. 22 target, release outside the gate, braking envelope.
    v_active = mode_velocity(params, f_c)
    to_zero = jnp.minimum(jnp.abs(rho) / params.tau_release, _brake_speed(params.a_max, jnp.abs(rho), dt))
    v_release = -jnp.sign(rho) * to_zero
    v_star = jnp.where(gate, v_active, v_release)
    v_hi = _brake_speed(params.a_max, params.rho_max - rho, dt)
    v_lo = -_brake_speed(params.a_max, params.rho_max + rho, dt)
    v_star = jnp.clip(v_star, v_lo, v_hi)

    # eq. 23: acceleration- and displacement-limited integration; frozen after completion.
    dv_max = params.a_max * dt
    v_new = v_prev + jnp.clip(v_star - v_prev, -dv_max, dv_max)
    rho_new = jnp.clip(rho + v_new * dt, -params.rho_max, params.rho_max)
    freeze = z_bar | ~dt_ok
    v_new = jnp.where(z_bar, 0.0, jnp.where(dt_ok, v_new, v_prev))
    rho_new = jnp.where(freeze, rho, rho_new)

    # eq. 20 command; hold the last command after completion or on a non-finite nominal.
    c = rho_new * n
    p_cmd = jnp.where(nominal_ok, p0, 0.0) + c
    q_cmd = jnp.where(nominal_ok, q0 / jnp.where(nominal_ok, q_norm, 1.0), state.q_last)
    K_cmd = jnp.where(nominal_ok, K0, 0.0)
    holding = (z_bar | ~nominal_ok) & state.has_last
    p_d = jnp.where(holding, state.p_last, p_cmd)
    q_d = jnp.where(holding, state.q_last, q_cmd)
    K_d = jnp.where(holding, state.K_last, K_cmd)
    command_valid = nominal_ok | state.has_last

    new_state = State(rho=rho_new, v=v_new, a_bar=a_bar, cnt_above=cnt_above, cnt_below=cnt_below,
                      z_bar=z_bar, cnt_z=cnt_z, n_ref=n, has_ref=has_ref, p_last=p_d, q_last=q_d,
                      K_last=K_d, has_last=command_valid)
    out = Outputs(p_d=p_d, q_d=q_d, K_d=K_d, c=c, n=n, rho=rho_new, v=v_new, v_star=v_star, f_c=f_c,
                  gate=gate.astype(fdt), a_bar=a_bar, z_bar=z_bar, dir_valid=dir_valid, safe=safe,
                  fresh=fresh, retreat=fresh & (f_c >= params.f_over), holding=holding,
                  command_valid=command_valid)
    return new_state, out


def run(params: Params, state: State, inputs: Inputs):
    """Scan :func:`step` over the leading (time) axis of ``inputs``; returns ``(State, Outputs)``
    with outputs stacked ``(T, ...)``."""
    return jax.lax.scan(lambda s, x: step(params, s, x), state, inputs)
