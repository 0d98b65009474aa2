"""DoF-specific, uncertainty-aware energy tanks for physical intention detection.

Energy tanks (paper 003), Sec. III-A and IV-A..D. One tank per Cartesian DoF ``m`` (``M = 6`` for a
full wrench ``[F_x, F_y, F_z, tau_x, tau_y, tau_z]``; any ``M`` works). Per control tick:

* input / output power, eq. 2 per DoF: ``P_in,m = xdot_m F_e,m``, ``P_out,m = h_m P_in,m``;
* tank dynamics, eq. 3 per DoF (eq. 14, reconstruction, ``papers/README.md``)
  ``Edot_m = P_in,m - P_out,m - w_m P_d,m``, integrated by explicit Euler and clipped to
  ``[0, E_max,m]``, where the dissipation weight is ``w_m = max(1 - h_m, dissipation_floor)``;
* interaction ratio ``h_m`` from the tank energy, eq. 4;
* uncertainty-aware dissipation from the KMP variance of the DoF, eq. 15 (reconstruction, linear or
  log-variance interpolation);
* variable stiffness ``K_m = K_P,m (1 - h_m) + K_min,m h_m``, eq. 16 (reconstruction);
* the via-point trigger ``h_m >= h_th`` (Algorithm 1 lines 16-18), emitted as
  :class:`ViaPointEvent` data, and its DoF-specific KMP via-point of eq. 17 inserted with
  :mod:`cmpjax.primitives.kmp` (:func:`apply_via_points`).

Reconstruction note on ``dissipation_floor``: with the literal eq. 3 weight ``(1 - h)`` a tank that
reaches ``E_max`` has ``h = 1`` and ``Edot = 0`` whatever the force, so it never empties once the
human lets go (the paper's Fig. 3 shows it does). A small floor ``w >= dissipation_floor`` (default
0.05) restores the decay; ``dissipation_floor=0`` gives the literal equations.

The functions follow the optax pattern and are ``lax.scan``-able; every array broadcasts over leading
axes, so ``B`` parallel tanks are just a state of shape ``(B, M)``.
"""
from __future__ import annotations

from typing import Optional

import jax
import jax.numpy as jnp
from flax import struct

from cmpjax._checks import trailing
from cmpjax.primitives import kmp

#: Variance-to-dissipation maps of eq. 15.
VARIANCE_MAPS = ("linear", "log")


@struct.dataclass
class Params:
    """Hyperparameters of ``M`` DoF-specific tanks; every array has shape ``(..., M)``.

    Attributes:
      E_max: tank size ``E_max,m`` (J), eq. 4.
      E_star: energy ``E*_m < E_max,m`` at which ``h_m`` starts to rise (J), eq. 4.
      P_d_min, P_d_max: dissipation rate range (W), eq. 15.
      sigma2_min, sigma2_max: KMP variance range mapped onto ``[P_d_min, P_d_max]`` (m^2 or rad^2), eq. 15.
      K_P: nominal stiffness (N/m for translation, Nm/rad for rotation), eq. 16.
      K_min: stiffness at full intention ``h_m = 1`` (same units), eq. 16 (reconstruction).
      h_th: via-point threshold on ``h_m`` (Algorithm 1, eq. 17).
      dissipation_floor: minimum dissipation weight (reconstruction, see module docstring), scalar.
      dt: control period (s), scalar.
      variance_map: ``"linear"`` or ``"log"`` interpolation of eq. 15 (static).
    """

    E_max: jnp.ndarray
    E_star: jnp.ndarray
    P_d_min: jnp.ndarray
    P_d_max: jnp.ndarray
    sigma2_min: jnp.ndarray
    sigma2_max: jnp.ndarray
    K_P: jnp.ndarray
    K_min: jnp.ndarray
    h_th: jnp.ndarray
    dissipation_floor: jnp.ndarray
    dt: jnp.ndarray
    variance_map: str = struct.field(pytree_node=False, default="linear")


def make_params(
    n_dof: int = 6,
    *,
    E_max=1.0,
    E_star=0.5,
    P_d_min=0.01,
    P_d_max=0.5,
    sigma2_min=0.01,
    sigma2_max=1.0,
    K_P=(1000.0, 1000.0, 1000.0, 100.0, 100.0, 100.0),
    K_min=None,
    h_th=0.8,
    dissipation_floor=0.05,
    dt=1e-3,
    variance_map: str = "linear",
    dtype=None,
) -> Params:
    """Build :class:`Params`, broadcasting scalars to ``(n_dof,)``.

    Defaults are the fixed-pose experiment of Energy tanks Sec. V-A (``E_max = 1``, ``E* = 0.5``,
    ``P_d in [0.01, 0.5]``, ``sigma2 in [0.01, 1]``, ``K_P = diag(1000 x3, 100 x3)``) and
    ``h_th = 0.8`` of Sec. V-B. ``K_min`` defaults to ``0.1 K_P`` (reconstruction: not given).

    Raises:
      ValueError: ``E_max <= 0``, ``E_star >= E_max``, ``sigma2_min >= sigma2_max``, non-positive ``dt``, negative
        dissipation, an unknown ``variance_map``, or a ``K_P`` whose length is not ``n_dof``.
    """
    if variance_map not in VARIANCE_MAPS:
        raise ValueError(f"variance_map must be one of {VARIANCE_MAPS}, got {variance_map!r}")
    dtype = dtype or jnp.zeros(()).dtype
    vec = lambda name, v: _dof_vector(name, v, n_dof, dtype)
    K_P = vec("K_P", K_P)
    K_min = 0.1 * K_P if K_min is None else vec("K_min", K_min)
    p = dict(E_max=vec("E_max", E_max), E_star=vec("E_star", E_star), P_d_min=vec("P_d_min", P_d_min),
             P_d_max=vec("P_d_max", P_d_max), sigma2_min=vec("sigma2_min", sigma2_min),
             sigma2_max=vec("sigma2_max", sigma2_max), K_P=K_P, K_min=K_min)
    checks = [("E_max > 0", p["E_max"] > 0), ("E_star < E_max", p["E_star"] < p["E_max"]), ("E_star >= 0", p["E_star"] >= 0),
              ("sigma2_min < sigma2_max", p["sigma2_min"] < p["sigma2_max"]),
              ("0 <= P_d_min <= P_d_max", (p["P_d_min"] >= 0) & (p["P_d_min"] <= p["P_d_max"])),
              ("K_min <= K_P", p["K_min"] <= p["K_P"])]
    if variance_map == "log":
        checks.append(("sigma2_min > 0 for the log map", p["sigma2_min"] > 0))
    for what, ok in checks:
        if not bool(jnp.all(ok)):
            raise ValueError(f"energy tank params need {what}; got {p}")
    if not float(dt) > 0 or not 0.0 <= float(dissipation_floor) <= 1.0:
        raise ValueError(f"need dt > 0 and 0 <= dissipation_floor <= 1, got dt={dt}, "
                         f"dissipation_floor={dissipation_floor}")
    return Params(**p, h_th=jnp.asarray(h_th, dtype), dissipation_floor=jnp.asarray(dissipation_floor, dtype),
                      dt=jnp.asarray(dt, dtype), variance_map=variance_map)


def _dof_vector(name, v, n_dof, dtype):
    v = jnp.asarray(v, dtype)
    if v.ndim == 0:
        return jnp.full((n_dof,), v, dtype)
    return trailing(name, v, (n_dof,))


@struct.dataclass
class State:
    """Tank energies ``E`` (J), shape ``(..., M)``."""

    E: jnp.ndarray


@struct.dataclass
class Inputs:
    """One control tick's inputs; each ``(..., M)``.

    Attributes:
      xdot: Cartesian velocity per DoF (m/s, rad/s), e.g. ``[v; omega]`` of the TCP in the base frame.
      F_e: external wrench per DoF (N, Nm), e.g. the momentum-observer estimate of eq. 9.
      sigma2: KMP predictive variance per DoF at the current input (diagonal of eq. 11).
    """

    xdot: jnp.ndarray
    F_e: jnp.ndarray
    sigma2: jnp.ndarray


@struct.dataclass
class Outputs:
    """Per-tick outputs, each ``(..., M)`` except ``valid`` ``(...)``.

    Attributes:
      E: tank energy after the step (J).  h: interaction ratio, eq. 4.  K: stiffness, eq. 16.
      P_in, P_out: powers, eq. 2 (W).  P_d: dissipation rate, eq. 15 (W).
      trigger: ``h >= h_th``, the DoF mask ``D`` of Algorithm 1 / eq. 17 (bool).
      valid: inputs were finite; on invalid input the tank holds its energy (safe hold).
    """

    E: jnp.ndarray
    h: jnp.ndarray
    K: jnp.ndarray
    P_in: jnp.ndarray
    P_out: jnp.ndarray
    P_d: jnp.ndarray
    trigger: jnp.ndarray
    valid: jnp.ndarray


def init(params: Params, E0: Optional[jnp.ndarray] = None) -> State:
    """Empty tanks (``E = 0``), or ``E0`` clipped to ``[0, E_max]``; shape ``(..., M)``."""
    if E0 is None:
        return State(E=jnp.zeros_like(params.E_max))
    E0 = trailing("E0", E0, params.E_max.shape[-1:])
    return State(E=jnp.clip(E0, 0.0, params.E_max))


def interaction_ratio(params: Params, E: jnp.ndarray) -> jnp.ndarray:
    """Interaction ratio ``h`` from tank energy, Energy tanks eq. 4; ``(..., M)`` in ``[0, 1]``."""
    return jnp.clip((E - params.E_star) / (params.E_max - params.E_star), 0.0, 1.0)


def dissipation(params: Params, sigma2: jnp.ndarray) -> jnp.ndarray:
    """Uncertainty-aware dissipation rate ``P_d`` (W), Energy tanks eq. 15 (reconstruction).

    ``P_d = P_d_min + (P_d_max - P_d_min) * clip(u, 0, 1)`` with
    ``u = (sigma2 - sigma2_min) / (sigma2_max - sigma2_min)`` (``variance_map="linear"``) or
    ``u = log(sigma2 / sigma2_min) / log(sigma2_max / sigma2_min)`` (``"log"``; non-positive
    variances map to ``P_d_min``). Higher variance => faster emptying.

    Args:
      sigma2: KMP variance per DoF, ``(..., M)``.
    """
    if params.variance_map == "log":
        tiny = jnp.finfo(jnp.result_type(sigma2, params.sigma2_min)).tiny
        safe = jnp.where(sigma2 > tiny, sigma2, params.sigma2_min)
        u = jnp.log(safe / params.sigma2_min) / jnp.log(params.sigma2_max / params.sigma2_min)
        u = jnp.where(sigma2 > tiny, u, 0.0)
    else:
        u = (sigma2 - params.sigma2_min) / (params.sigma2_max - params.sigma2_min)
    return params.P_d_min + (params.P_d_max - params.P_d_min) * jnp.clip(u, 0.0, 1.0)


def stiffness(params: Params, h: jnp.ndarray) -> jnp.ndarray:
    """Variable stiffness ``K = K_P (1 - h) + K_min h``, Energy tanks eq. 16 (reconstruction); ``(..., M)``."""
    return params.K_P * (1.0 - h) + params.K_min * h


def step(params: Params, state: State, inputs: Inputs) -> tuple[State, Outputs]:
    """Advance every DoF tank by one control tick ``dt`` (Energy tanks eqs. 2-4, 14-16, Algorithm 1).

    ``h`` in the tank derivative is the ratio at the start of the tick; the outputs' ``h``, ``K`` and
    ``trigger`` use the updated energy. Non-finite inputs on a DoF hold that tank (``valid`` false
    for the tick, no NaN propagates).
    """
    n = params.E_max.shape[-1:]
    xdot = trailing("xdot", inputs.xdot, n)
    F_e = trailing("F_e", inputs.F_e, n)
    sigma2 = trailing("sigma2", inputs.sigma2, n)
    E = trailing("state.E", state.E, n)
    finite = jnp.isfinite(xdot) & jnp.isfinite(F_e) & jnp.isfinite(sigma2)
    xdot, F_e, sigma2 = (jnp.where(finite, v, 0.0) for v in (xdot, F_e, sigma2))

    h = interaction_ratio(params, E)
    P_in = xdot * F_e                                                   # eq. 2, per DoF
    P_out = h * P_in                                                    # eq. 2 with F_h = h F_e (eq. 1)
    P_d = dissipation(params, sigma2)                                   # eq. 15
    weight = jnp.maximum(1.0 - h, params.dissipation_floor)
    E_dot = P_in - P_out - weight * P_d                                 # eq. 3 / 14
    E_new = jnp.clip(E + params.dt * E_dot, 0.0, params.E_max)
    E_new = jnp.where(finite, E_new, E)

    h_new = interaction_ratio(params, E_new)                            # eq. 4
    out = Outputs(E=E_new, h=h_new, K=stiffness(params, h_new), P_in=P_in, P_out=P_out, P_d=P_d,
                      trigger=h_new >= params.h_th, valid=jnp.all(finite, axis=-1))
    return State(E=E_new), out


@struct.dataclass
class ViaPointEvent:
    """DoF-specific via-point data emitted at one tick (Energy tanks Algorithm 1 lines 16-20).

    Attributes:
      s: KMP input of the correction (time, s), shape ``(...)``.
      mask: triggered DoFs ``h_m >= h_th``, the diagonal of ``D``, bool ``(..., M)``.
      x: measured DoF values ``x_bar_t`` at ``s`` ``(..., M)`` (m; orientation as axis-angle, rad).
      valid: at least one DoF triggered, bool ``(...)``; an invalid event changes nothing.
    """

    s: jnp.ndarray
    mask: jnp.ndarray
    x: jnp.ndarray
    valid: jnp.ndarray


def via_point_event(s_t, x_t, out: Outputs) -> ViaPointEvent:
    """Via-point data for the DoFs whose tank triggered this tick (``out.trigger``, Algorithm 1)."""
    x_t = trailing("x_t", x_t, out.trigger.shape[-1:])
    mask = out.trigger & out.valid[..., None]
    return ViaPointEvent(s=jnp.asarray(s_t, x_t.dtype), mask=mask, x=x_t, valid=jnp.any(mask, axis=-1))


def apply_via_points(kmp_params, ref, event: ViaPointEvent, gamma=1e-5):
    """Insert an event's DoF-specific via-point into a KMP reference (Energy tanks eq. 17, line 22).

    For ``D = diag(event.mask)`` the inserted point has ``mu_m = x_m`` on triggered DoFs, the
    nearest reference mean elsewhere, and ``Sigma = (I - D) Sigma_t (I - D) + gamma D``. It is built
    with :func:`cmpjax.primitives.kmp.dof_via_point` one triggered DoF at a time; each step finds the
    point just inserted at ``s`` as the nearest one and replaces it, so the composition is exactly
    eq. 17 with the multi-DoF ``D``. DoFs of the reference distribution must be the tank DoFs.

    Args:
      kmp_params: :class:`cmpjax.primitives.kmp.KMPParams`.
      ref: :class:`cmpjax.primitives.kmp.Reference` with ``O = M`` outputs.
      event: one (unbatched) :class:`ViaPointEvent`.
      gamma: variance of corrected DoFs (Sec. V-B uses ``1e-5``).

    Returns:
      the updated reference (unchanged where ``event.mask`` is all false).
    """
    M = event.mask.shape[-1]
    if ref.mu.shape[-1] != M:
        raise ValueError(f"KMP reference has {ref.mu.shape[-1]} outputs, the tank event {M} DoFs")

    def body(m, r):
        new = kmp.insert(kmp_params, r, *kmp.dof_via_point(r, event.s, event.x[m], m, gamma))
        return jax.tree_util.tree_map(lambda a, b: jnp.where(event.mask[m], a, b), new, r)

    return jax.lax.fori_loop(0, M, body, ref)
