"""Demonstration labels for GIPD: interaction axes, signed direction, validity/confidence, stiffness.

GIPD Sec. III-A. From synchronised kinesthetic motion and wrench of one demonstration (frames
along axis ``-2``; leading axes broadcast):

* motion axis ``m_i = eig_1(sum_k w_ik v_k v_k^T)`` (eq. 5), the principal eigenvector of the
  windowed, weighted velocity outer products;
* contact axis ``s_i = (I - m m^T) f_bar_i / (|(I - m m^T) f_bar_i| + eps)`` with the windowed mean
  reaction force ``f_bar_i = sum_k w_ik f_k`` (eq. 5); ``s`` points along the reaction, i.e. out of
  the contact surface;
* the task-selected signed interaction direction (eq. 5, Table I): ``"contact"`` (BoxFlip) selects
  ``n = -s``, signed *into* the contact surface; ``"motion"`` (MCB, LEGO) selects ``n = m`` signed
  toward progress (by default the demonstration's net displacement, i.e. from the initial toward
  the toggled / seated state). With these signs eq. 19 ``f_c = max(0, -f.n)`` is the support
  compression / the resistance to progress.
* per-frame geometric validity ``nu_i`` and confidence ``gamma_i`` for the weighted direction loss
  (eq. 18), and the offline stiffness of eqs. 6-7.

Reconstructions (the paper gives no formulas; constants in :class:`LabelParams`): the window
weights ``w_ik`` are a truncated Gaussian in frame offset (``sigma``, ``half_width``) times an
optional per-frame mask, normalised to sum 1 over in-range frames; ``nu_i`` requires finite data,
an RMS window speed of at least ``v_min`` and, for the contact selection, a tangential mean force of
at least ``f_min``; ``gamma_i`` is the velocity anisotropy ``(lam1 - lam2) / lam1`` of the window
(times, for the contact selection, the force-direction coherence ``|f_bar_perp| / mean|f_perp|``).
Invalid frames keep a direction on S2 for the GIP fit while ``nu = 0`` removes them from eq. 18:
frames after the first valid one take the nearest earlier valid frame; *pre-contact* frames (before
the first valid frame) take the direction of the first stable contact (:func:`pre_contact_direction`)
or a direction the caller gives (e.g. the task's nominal direction pooled over all demonstrations,
:func:`nominal_direction`). Why not the first valid frame: its window ``W_i`` still straddles the
contact onset (mostly approach motion), so its eq. 5 axis is a transient (BoxFlip: ``|n_y|`` up to
0.76 where the settled contact direction has ``n_y ~ 0``), and those pre-contact directions become
the chart centres of the early training windows. Valid frames keep eqs. 5-7 unchanged.

Forces are the calibrated base-frame reaction the environment exerts on the tool, in N.
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from flax import struct

from cmpjax._checks import positive, trailing
from cmpjax.geometry import quaternion as quat
from cmpjax.geometry import spd
from cmpjax.methods.gipd.config import LabelsConfig
from cmpjax.primitives import gip, prodmp
from cmpjax.primitives.dmp import finite_diff

SELECTIONS = ("contact", "motion")


@struct.dataclass
class LabelParams:
    """Label hyperparameters. ``half_width`` (frames, static) and ``sigma`` (frames) shape the window;
    ``v_min`` m/s and ``f_min`` N validity thresholds; ``eps`` of eq. 5; eq. 6 ``f_low < f_high`` (N);
    eq. 7 ``k_max``, ``k_min``, ``k_perp`` (N/m, > 0). Pre-contact direction (static, frames; see
    :func:`pre_contact_direction`): the first stable contact is averaged over ``n_stable`` frames
    starting ``settle`` frames after the first valid one (``settle < 0``: ``half_width``)."""
    sigma: jnp.ndarray
    v_min: jnp.ndarray
    f_min: jnp.ndarray
    eps: jnp.ndarray
    f_low: jnp.ndarray
    f_high: jnp.ndarray
    k_max: jnp.ndarray
    k_min: jnp.ndarray
    k_perp: jnp.ndarray
    half_width: int = struct.field(pytree_node=False, default=10)
    settle: int = struct.field(pytree_node=False, default=-1)
    n_stable: int = struct.field(pytree_node=False, default=5)

    @property
    def settle_frames(self) -> int:
        return self.half_width if self.settle < 0 else self.settle


_D = LabelsConfig()


def make_label_params(half_width: int = _D.half_width, sigma: float = 4.0, v_min: float = 2e-3,
                      f_min: float = 1.0, eps: float = 1e-6, f_low: float = _D.f_low,
                      f_high: float = _D.f_high, k_max: float = _D.k_max, k_min: float = _D.k_min,
                      k_perp: float = _D.k_perp, settle: int | None = _D.settle_frames,
                      n_stable: int = _D.stable_frames) -> LabelParams:
    """Validated :class:`LabelParams` (defaults: the GIPD experiment's :class:`LabelsConfig`;
    reconstructions, the paper gives none)."""
    if int(half_width) < 0:
        raise ValueError(f"half_width must be >= 0, got {half_width!r}")
    for name, val in (("sigma", sigma), ("eps", eps), ("k_max", k_max), ("k_min", k_min),
                      ("k_perp", k_perp)):
        positive(name, val)
    if not f_high > f_low:
        raise ValueError(f"f_high must be > f_low, got f_low={f_low!r}, f_high={f_high!r}")
    if v_min < 0 or f_min < 0:
        raise ValueError("v_min and f_min must be >= 0")
    if settle is not None and int(settle) < 0:
        raise ValueError(f"settle must be >= 0 or None (= half_width), got {settle!r}")
    positive("n_stable", n_stable)
    fl = jnp.result_type(float)
    a = lambda x: jnp.asarray(x, fl)
    return LabelParams(sigma=a(sigma), v_min=a(v_min), f_min=a(f_min), eps=a(eps), f_low=a(f_low),
                       f_high=a(f_high), k_max=a(k_max), k_min=a(k_min), k_perp=a(k_perp),
                       half_width=int(half_width), settle=-1 if settle is None else int(settle),
                       n_stable=int(n_stable))


@struct.dataclass
class Labels:
    """Per-frame labels, shapes ``(..., T, ·)``.

    ``m`` (3,) signed motion axis; ``s`` (3,) contact axis along the reaction (eq. 5); ``n`` (3,)
    task-selected signed direction; ``nu`` validity in {0, 1}; ``gamma`` confidence in [0, 1]
    (eq. 18); ``f_bar`` (3,) windowed mean force, N; ``alpha`` (eq. 6); ``K`` (3, 3) stiffness, N/m
    (eq. 7); ``speed_rms`` window RMS speed, m/s."""
    m: jnp.ndarray
    s: jnp.ndarray
    n: jnp.ndarray
    nu: jnp.ndarray
    gamma: jnp.ndarray
    f_bar: jnp.ndarray
    alpha: jnp.ndarray
    K: jnp.ndarray
    speed_rms: jnp.ndarray


def window_kernel(params: LabelParams):
    """Gaussian window weights over offsets ``-h..h`` (``(2h+1,)``, unnormalised). Reconstruction."""
    off = jnp.arange(-params.half_width, params.half_width + 1, dtype=params.sigma.dtype)
    return jnp.exp(-0.5 * (off / params.sigma) ** 2)


def _windowed(x, kernel, weight):
    """Windowed weighted sum ``y_i = sum_j kernel_j weight_{i+j} x_{i+j}`` over in-range frames.

    ``x (..., T, *F)`` with ``weight (..., T)`` (feature axes F inferred from the rank difference),
    ``kernel (2h+1,)`` symmetric, from offset ``-h``. Returns ``(y, wsum)``, ``wsum_i = sum_j
    kernel_j weight_{i+j}``. One 1-D convolution per channel (zero padding at the ends).
    """
    feat = x.ndim - weight.ndim
    wx = x * weight.reshape(weight.shape + (1,) * feat)
    T = weight.shape[-1]

    def conv(a, tax):
        at = jnp.moveaxis(a, tax, -1)
        flat = at.reshape(-1, T)
        y = jax.vmap(lambda r: jnp.convolve(r, kernel, mode="same"))(flat)
        return jnp.moveaxis(y.reshape(at.shape), -1, tax)

    return conv(wx, x.ndim - 1 - feat), conv(weight, weight.ndim - 1)


def _safe_norm(x, axis=-1, keepdims=False):
    sq = jnp.sum(x * x, axis=axis, keepdims=keepdims)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def _fill_invalid(x, valid, fallback, pre=None):
    """Replace invalid frames of ``x (..., T, 3)`` by the nearest earlier valid frame; frames before
    the first valid one by ``pre (..., 3)`` (default: the first valid frame); ``fallback (..., 3)``
    if no frame is valid."""
    T = valid.shape[-1]
    idx = jnp.arange(T)
    prev = jax.lax.cummax(jnp.where(valid, idx, -1), axis=valid.ndim - 1)
    nxt = jnp.flip(jax.lax.cummin(jnp.flip(jnp.where(valid, idx, T), -1), axis=valid.ndim - 1), -1)
    src = jnp.where(prev >= 0, prev, jnp.where(nxt < T, nxt, 0))
    filled = jnp.take_along_axis(x, src[..., None], axis=-2)
    if pre is not None:
        filled = jnp.where((prev < 0)[..., None], pre[..., None, :], filled)
    any_valid = jnp.any(valid, axis=-1, keepdims=True)[..., None]
    return jnp.where(valid[..., None], x, jnp.where(any_valid, filled, fallback[..., None, :]))


def _unit(x, fallback):
    nrm = _safe_norm(x, keepdims=True)
    return jnp.where(nrm > 1e-9, x / jnp.where(nrm > 1e-9, nrm, 1.0), fallback)


def pre_contact_direction(n, valid, gamma, params: LabelParams, fallback=None):
    """Direction of the first *stable* contact, for the pre-contact frames (reconstruction).

    The eq. 5 axis of the first valid frames is a transient: their window ``W_i`` (half-width
    ``h``) still reaches back into the approach. From ``settle`` frames (default ``h``) after the
    first valid frame ``i0`` the window lies in contact; the direction is the confidence-weighted
    mean ``sum gamma_k n_k`` over the valid frames ``k in [i0 + settle, i0 + settle + n_stable)``,
    normalised (deterministic: no sampling). A valid run shorter than that uses its valid frames up
    to there, unweighted if all their ``gamma`` are 0.

    Args:
      n: ``(..., T, 3)`` signed directions (valid frames: eq. 5). valid: ``(..., T)`` bool.
      gamma: ``(..., T)`` confidences. fallback: ``(..., 3)`` unit direction where nothing is valid
        (default ``-z``).
    Returns:
      ``(..., 3)`` unit direction.
    """
    valid = jnp.asarray(valid, bool)
    T = valid.shape[-1]
    t = jnp.arange(T)
    i0 = jnp.argmax(valid, axis=-1)[..., None]
    lo, hi = i0 + params.settle_frames, i0 + params.settle_frames + params.n_stable
    g = jnp.where(valid, jnp.asarray(gamma, n.dtype), 0.0)
    w = jnp.where((t >= lo) & (t < hi), g, 0.0)
    early = jnp.where(valid & (t >= i0) & (t < hi), 1.0, 0.0).astype(n.dtype)
    w = jnp.where(jnp.sum(w, -1, keepdims=True) > 0, w,
                  jnp.where(jnp.sum(early * g, -1, keepdims=True) > 0, early * g, early))
    d = jnp.sum(jnp.where(w[..., None] > 0, w[..., None] * n, 0.0), axis=-2)
    if fallback is None:
        fallback = jnp.broadcast_to(jnp.array([0.0, 0.0, -1.0], n.dtype), d.shape)
    return _unit(d, fallback)


def nominal_direction(directions, weights=None):
    """Task-level nominal interaction direction ``n0``: the normalised (weighted) mean of the
    per-demonstration directions ``(M, 3)`` (e.g. :func:`pre_contact_direction` of every
    demonstration of one task). Returns ``(3,)``."""
    d = jnp.asarray(directions)
    w = jnp.ones(d.shape[:-1], d.dtype) if weights is None else jnp.asarray(weights, d.dtype)
    m = jnp.sum(w[..., None] * d, axis=tuple(range(d.ndim - 1)))
    return _unit(m, jnp.array([0.0, 0.0, -1.0], d.dtype))


def sign_toward(axis, ref):
    """Flip ``axis (..., 3)`` so that ``axis . ref >= 0`` (``ref`` broadcast). Table I signing."""
    d = jnp.sum(axis * ref, axis=-1, keepdims=True)
    return jnp.where(d < 0, -axis, axis)


def motion_axis(v, params: LabelParams, mask=None):
    """Unsigned motion axis of GIPD eq. 5 for each frame.

    Args:
      v: TCP linear velocity ``(..., T, 3)``, m/s. mask: optional ``(..., T)`` frame weights.
    Returns:
      ``(m, lam, speed_rms)``: unit axes ``(..., T, 3)`` (eigenvector sign arbitrary), eigenvalues of
      the normalised windowed second moment ``(..., T, 3)`` in descending order (m^2/s^2), and
      ``sqrt(trace)`` (RMS window speed, m/s).
    """
    v = trailing("v", v, (3,))
    w = jnp.ones(v.shape[:-1], v.dtype) if mask is None else jnp.broadcast_to(
        jnp.asarray(mask, v.dtype), v.shape[:-1])
    fin = jnp.all(jnp.isfinite(v), -1)
    w = jnp.where(fin, w, 0.0)
    v = jnp.where(fin[..., None], v, 0.0)
    outer = v[..., :, None] * v[..., None, :]
    M, ws = _windowed(outer, window_kernel(params), w)
    M = M / jnp.where(ws > 0, ws, 1.0)[..., None, None]
    lam, vec = spd.eigh3(M)
    lam = jnp.flip(lam, -1)
    m = vec[..., :, -1]
    tr = jnp.sum(lam, -1)
    pos = tr > 0
    return m, lam, jnp.where(pos, jnp.sqrt(jnp.where(pos, tr, 1.0)), 0.0)


def contact_axis(f, m, params: LabelParams, mask=None):
    """Contact axis ``s`` and mean force ``f_bar`` of GIPD eq. 5 (``s`` along the reaction).

    Args:
      f: reaction force ``(..., T, 3)``, N. m: motion axes ``(..., T, 3)`` (unit, sign irrelevant).
    Returns:
      ``(s, f_bar, f_perp_norm, coherence)``: ``s`` ``(..., T, 3)``, ``f_bar`` ``(..., T, 3)``,
      ``|(I - m m^T) f_bar|`` ``(..., T)`` N, and the coherence ``|f_bar_perp| / mean_k |(I - m_k m_k^T)
      f_k|`` clipped to [0, 1] (1 when the orthogonal force keeps its direction in the window).
    """
    f = trailing("f", f, (3,))
    w = jnp.ones(f.shape[:-1], f.dtype) if mask is None else jnp.broadcast_to(
        jnp.asarray(mask, f.dtype), f.shape[:-1])
    fin = jnp.all(jnp.isfinite(f), -1)
    w = jnp.where(fin, w, 0.0)
    f = jnp.where(fin[..., None], f, 0.0)
    kern = window_kernel(params)
    fs, ws = _windowed(f, kern, w)
    norm_w = jnp.where(ws > 0, ws, 1.0)[..., None]
    f_bar = fs / norm_w
    proj = lambda x: x - jnp.sum(x * m, -1, keepdims=True) * m
    fp = proj(f_bar)
    fp_norm = _safe_norm(fp)
    s = fp / (fp_norm[..., None] + params.eps)
    # Coherence of the force orthogonal to the motion within the window:
    # |f_bar_perp| / mean_k |(I - m_k m_k^T) f_k| (each frame projected with its own axis).
    pn, _ = _windowed(_safe_norm(proj(f))[..., None], kern, w)
    mean_abs = pn[..., 0] / norm_w[..., 0]
    coherence = jnp.clip(fp_norm / (mean_abs + params.eps), 0.0, 1.0)
    return s, f_bar, fp_norm, coherence


def stiffness(f_norm, n, params: LabelParams):
    """Offline stiffness of GIPD eqs. 6-7.

    ``alpha = clip((|f| - f_low) / (f_high - f_low), 0, 1)``, ``k_par = (1 - alpha) k_max + alpha
    k_min``, ``K = k_perp I + (k_par - k_perp) n n^T``: eigenvalue ``k_par`` along ``n`` and
    ``k_perp`` (twice) orthogonal to it, so SPD whenever ``k_min, k_max, k_perp > 0``.

    Args:
      f_norm: contact force magnitude ``(...)``, N. n: unit directions ``(..., 3)``.
    Returns:
      ``(K (..., 3, 3) N/m, alpha (...))``.
    """
    n = trailing("n", n, (3,))
    alpha = jnp.clip((f_norm - params.f_low) / (params.f_high - params.f_low), 0.0, 1.0)
    k_par = (1.0 - alpha) * params.k_max + alpha * params.k_min
    eye = jnp.eye(3, dtype=n.dtype)
    K = params.k_perp * eye + (k_par - params.k_perp)[..., None, None] * (n[..., :, None] * n[..., None, :])
    return K, alpha


def interaction_labels(v, f, params: LabelParams, selection: str, progress_ref=None,
                       mask=None, pre_contact=None) -> Labels:
    """All demonstration labels of GIPD Sec. III-A for one (or a batch of) demonstration(s).

    Args:
      v: TCP velocity ``(..., T, 3)`` m/s (see :func:`velocity` for positions).
      f: reaction force on the tool ``(..., T, 3)`` N (base frame).
      selection: ``"contact"`` (n = -s, into the surface; BoxFlip) or ``"motion"`` (n = m toward
        progress; MCB, LEGO), Table I. Static.
      progress_ref: direction of progress for signing ``m``, ``(..., 3)`` or ``(..., T, 3)``;
        default: the net displacement ``sum_k v_k`` of the demonstration (initial -> final state).
      mask: optional ``(..., T)`` frame weights (0 drops a frame from every window).
      pre_contact: direction ``(3,)`` or ``(..., 3)`` for the frames before the first valid one;
        default (None): each demonstration's first stable contact (:func:`pre_contact_direction`).
        Later invalid frames take the nearest earlier valid frame.
    Returns:
      :class:`Labels`.
    """
    if selection not in SELECTIONS:
        raise ValueError(f"selection must be one of {SELECTIONS}, got {selection!r}")
    v = trailing("v", v, (3,))
    f = trailing("f", f, (3,))
    v, f = jnp.broadcast_arrays(v, f)
    m_raw, lam, speed = motion_axis(v, params, mask)
    if progress_ref is None:
        vf = jnp.where(jnp.isfinite(v), v, 0.0)
        progress_ref = jnp.sum(vf, axis=-2)
    progress_ref = jnp.asarray(progress_ref, v.dtype)
    if progress_ref.ndim == v.ndim - 1:
        progress_ref = progress_ref[..., None, :]
    m = sign_toward(m_raw, progress_ref)
    s, f_bar, fp_norm, coherence = contact_axis(f, m, params, mask)

    eps = params.eps
    finite = jnp.all(jnp.isfinite(v), -1) & jnp.all(jnp.isfinite(f), -1)
    if mask is not None:
        finite = finite & (jnp.broadcast_to(jnp.asarray(mask), finite.shape) > 0)
    gamma_m = jnp.clip((lam[..., 0] - lam[..., 1]) / (lam[..., 0] + eps), 0.0, 1.0)
    valid_m = finite & (speed >= params.v_min)
    if selection == "contact":
        n_raw = -s
        valid = valid_m & (fp_norm >= params.f_min)
        gamma = gamma_m * coherence
        fallback = jnp.broadcast_to(jnp.array([0.0, 0.0, -1.0], v.dtype), f_bar[..., 0, :].shape)
    else:
        n_raw = m
        valid = valid_m
        gamma = gamma_m
        ref_n = _safe_norm(progress_ref, keepdims=True)
        fallback = jnp.broadcast_to(
            jnp.where(ref_n > 0, progress_ref / jnp.where(ref_n > 0, ref_n, 1.0),
                      jnp.array([0.0, 0.0, 1.0], v.dtype)), v.shape)[..., 0, :]
    if pre_contact is None:
        pre = pre_contact_direction(n_raw, valid, jnp.where(valid, gamma, 0.0), params, fallback)
    else:
        pre = jnp.broadcast_to(jnp.asarray(pre_contact, v.dtype), fallback.shape)
        pre = _unit(pre, fallback)
    n = _fill_invalid(n_raw, valid, fallback, pre)
    nu = valid.astype(v.dtype)
    f_norm = _safe_norm(jnp.where(jnp.isfinite(f), f, 0.0))
    K, alpha = stiffness(f_norm, n, params)
    return Labels(m=m, s=s, n=n, nu=nu, gamma=jnp.where(valid, gamma, 0.0), f_bar=f_bar,
                  alpha=alpha, K=K, speed_rms=speed)


def velocity(p, dt):
    """TCP velocity ``(..., T, 3)`` from positions ``(..., T, 3)`` by central differences, m/s."""
    return finite_diff(trailing("p", p, (3,)), dt)


@struct.dataclass
class HorizonTargets:
    """Dense GIP training targets of every demonstrated horizon (GIPD Sec. III-C).

    ``X0 (M, H, 15)`` = ``V(G^0)`` of the fitted primitive (decoded from ``params``), ``params``
    :class:`~cmpjax.primitives.gip.GIPParams` ``(M, ...)``, ``boundary`` the ``(M,)`` batched boundary
    states (chart centres), ``X_demo (M, H, 15)`` the vectorised demonstration itself, ``nu``/``gamma``
    ``(M, H)`` eq. 18 weights and ``starts (M,)`` the first frame of each horizon."""
    X0: jnp.ndarray
    params: object
    boundary: object
    X_demo: jnp.ndarray
    nu: jnp.ndarray
    gamma: jnp.ndarray
    starts: jnp.ndarray


def horizon_targets(p, q, K, n, dt: float, horizon: int, labels: Labels = None, stride: int = 1,
                    config=None, ridge: float = 1e-8) -> HorizonTargets:
    """Fit each length-``horizon`` window of a demonstration with the GIP decoder: ``X^0 = V(G^0)``.

    GIPD Sec. III-C. The boundary state of the horizon starting at frame ``s`` is the demonstration
    at ``s`` with finite-difference velocities (``pdot``, world-frame ``omega`` from
    ``2 Log(q_{s+1} q_s^-1) / dt``, ``Kdot``, ``ndot``); the parameters are the least-squares GIP fit
    (:func:`cmpjax.primitives.gip.fit`) and ``X0`` its decoded tangent coordinates.

    Args:
      p ``(T, 3)`` m, q ``(T, 4)`` wxyz, K ``(T, 3, 3)`` N/m (e.g. :attr:`Labels.K`), n ``(T, 3)`` unit
        (e.g. :attr:`Labels.n`): one demonstration sampled every ``dt`` s (policy rate).
      horizon: ``H`` frames per window (static); stride: frames between window starts (static).
      labels: optional :class:`Labels` whose ``nu``/``gamma`` are cut into the same windows.
      config: :class:`~cmpjax.primitives.gip.GIPConfig` (default: ``tau = (H - 1) dt``).
    Returns:
      :class:`HorizonTargets` with ``M = (T - H) // stride + 1`` windows.
    """
    p = trailing("p", p, (3,))
    q = trailing("q", q, (4,))
    K = trailing("K", K, (3, 3))
    n = trailing("n", n, (3,))
    T, H = p.shape[-2], int(horizon)
    if p.ndim != 2 or not 2 <= H <= T or int(stride) < 1:
        raise ValueError(f"need p (T, 3) with 2 <= horizon <= T and stride >= 1, got p {p.shape}, "
                         f"horizon {horizon!r}, stride {stride!r}")
    positive("dt", dt)
    if config is None:
        config = gip.GIPConfig(prodmp.ProDMPConfig(tau=(H - 1) * float(dt)))
    tg = _horizon_targets(p, q, K, n, float(dt), H, int(stride), config, float(ridge))
    if labels is not None:
        idx = tg.starts[:, None] + jnp.arange(H)[None, :]
        tg = tg.replace(nu=labels.nu[idx], gamma=labels.gamma[idx])
    return tg


@functools.partial(jax.jit, static_argnames=("dt", "H", "stride", "config", "ridge"))
def _horizon_targets(p, q, K, n, dt, H, stride, config, ridge) -> HorizonTargets:
    """Jitted body of :func:`horizon_targets` (inputs checked there; ``nu``/``gamma`` ones)."""
    T = p.shape[-2]
    starts = jnp.arange(0, T - H + 1, stride)
    idx = starts[:, None] + jnp.arange(H)[None, :]
    pdot = finite_diff(p, dt)
    Kdot = jnp.gradient(K, dt, axis=-3)
    ndot = finite_diff(n, dt)
    omega = quat.log_at(q[:-1], q[1:]) / dt
    omega = jnp.concatenate([omega, omega[-1:]], 0)
    b = gip.boundary(p[starts], q[starts], K[starts], n[starts], pdot=pdot[starts],
                     omega=omega[starts], Kdot=Kdot[starts], ndot=ndot[starts], t=0.0)
    times = jnp.arange(H) * dt
    traj = gip.GIPTrajectory(p=p[idx], q=q[idx], K=K[idx], n=n[idx])
    params = gip.fit(traj, b, times, config, ridge=ridge)
    X0 = gip.decode_coords(params, b, times, config)
    X_demo = gip.vectorize(traj, b)
    ones = jnp.ones(idx.shape, p.dtype)
    return HorizonTargets(X0=X0, params=params, boundary=b, X_demo=X_demo, nu=ones, gamma=ones,
                          starts=starts)
