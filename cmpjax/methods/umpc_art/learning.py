"""uMPC-ART's learning protocol in simulation (Algorithm 1, Secs. 3.1, 3.3, 3.5).

1. **Demonstration** (the kinesthetic stand-in): the scene's scripted expert, aimed at the true
   hole, in the nominal condition, logged at the control rate. It is segmented at the moment the
   peg tip crosses the hole's top plane into an *alignment* stage (start -> the hole's entrance)
   and an *insertion* stage (entrance -> the assembled pose, where the TCP comes to rest), each
   fitted as a wDMP (eqs. 1-9) on the pose and the wrench the robot applied (the sensed wrench's
   opposite: the wDMP wrench is the ``lambda_stage`` the controller renders).
2. **Assistive reproductions** (the operator ensures alignment): closed-loop runs of the stage
   policy aimed at the true hole (the oracle goal). With a constant "mismatch" label and no
   retrieval the alignment check runs its whole ``detect_duration``: its wrench stream is the
   DDVFA's training stream of the *aligned* pattern (the paper's mode: learning only while
   alignment is ensured, so every other pattern mismatches). With a constant "aligned" label the
   policy inserts as soon as it can: that nominal reproduction's ``z = [e_x, edot_x, lambda_m]``
   (every stage, so that a nominal run is in distribution throughout) is the GMM's data.
   Runs aimed 2-3 mm off the true hole that check where they land (no exploration) give *jammed*
   streams for validation; every stream is labelled by where the peg really was during the check.
3. **Classifier** (:func:`fit_classifier`): min-max scaler and DDVFA fitted on the aligned
   training streams' spectral features; :func:`grid_search` picks window, overlap, pool size and
   vigilances on validation streams (aligned recognised, jammed rejected; Sec. 4, Fig. 5).
4. **Uncertainty** (:func:`select_uncertainty`): GMM on the standardised ``z`` (K by BIC; its
   covariance floor chosen on closed-loop validation worlds and the jammed runs) and the
   chi-square-shell calibration of eq. 22. The assistive insertions use uMPC-ART's stiffness at
   ``S = 0`` (``K_max``), what it does when certain, so a nominal evaluation run sees the data it
   was fitted on; the alignment checks alternate ``K_max`` and ``K_min``, since an evaluation's
   check runs at whichever ``S`` gives (a check at ``K_min`` pushes the peg deeper, and its
   wrench spectrum differs).
"""
from __future__ import annotations

import itertools
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from cmpjax.learn import art, gmm as gmm_lib, spectral, uncertainty
from cmpjax.methods.umpc_art.closed_loop import Classifier, Uncertainty
from cmpjax.methods.umpc_art.closed_loop import score as cl_score
from cmpjax.primitives import cartesian_dmp as cdmp
from cmpjax.primitives import wrench_dmp

SPEED_EPS = 2e-3      # m/s: the insertion ends where the TCP has come to rest


def segment_demo(tcp_pos, hole_top: float, speed_eps: float = SPEED_EPS, dt: float = 0.002) -> tuple[int, int]:
    """``(boundary, end)`` sample indices of a peg demonstration ``tcp_pos (T, 3)``: the first
    sample at or below the hole's top plane ``hole_top`` [m] (alignment -> insertion), and the
    last sample moving faster than ``speed_eps`` [m/s] (+1) after it."""
    p = np.asarray(tcp_pos)
    below = np.nonzero(p[:, 2] <= hole_top)[0]
    if below.size == 0:
        raise ValueError("the demonstration never reaches the hole's top plane: nothing to segment")
    b = int(below[0])
    speed = np.linalg.norm(np.diff(p, axis=0), axis=-1) / dt
    moving = np.nonzero(speed[b:] > speed_eps)[0]
    end = b + (int(moving[-1]) + 2 if moving.size else 2)
    return b, min(end, len(p) - 1)


def fit_stages(config: cdmp.CartesianDMPConfig, pos, quat, applied_wrench, dt: float, boundary: int, end: int):
    """Alignment and insertion wDMPs of a demonstration cut at ``boundary`` and trimmed at ``end``;
    returns ``(align, insert, insert_offset (3,))`` with the insertion's displacement."""
    sl = slice(0, end + 1)
    align, insert = wrench_dmp.fit_stages(config, jnp.asarray(pos[sl]), jnp.asarray(quat[sl]),
                                          jnp.asarray(applied_wrench[sl]), dt, [boundary])
    return align, insert, jnp.asarray(pos[end] - pos[boundary], jnp.float32)


def detect_streams(wrench, stage, detect_stage: int) -> list[np.ndarray]:
    """Per world the wrench samples ``(T_b, 6)`` logged in the alignment-check stage
    (``wrench (B, T, 6)``, ``stage (B, T)``); worlds that never reached it give an empty stream."""
    return [np.asarray(w)[np.asarray(s) == detect_stage] for w, s in zip(wrench, stage)]


def stream_features(sp: spectral.SpectralParams, streams: Sequence[np.ndarray]) -> list[np.ndarray]:
    """Unscaled spectral features ``(F_b, D)`` of each stream (streams shorter than a window: none)."""
    out = []
    for x in streams:
        out.append(np.asarray(spectral.features(sp, jnp.asarray(x))) if len(x) >= sp.window
                   else np.zeros((0, sp.n_features), np.float32))
    return out


def fit_classifier(sp: spectral.SpectralParams, art_params: art.DDVFAParams, aligned: Sequence[np.ndarray],
                   median_width: int = 5) -> Classifier:
    """Scaler and DDVFA learned on the aligned training streams' features (all of them, in order)."""
    feats = [f for f in stream_features(sp, aligned) if len(f)]
    if not feats:
        raise ValueError(f"no aligned training stream is as long as one window ({sp.window} samples)")
    X = np.concatenate(feats)
    scaler = spectral.fit_minmax(jnp.asarray(X))
    ap = art_params.replace(dim=sp.n_features)
    mem, _ = art.learn(ap, art.init(ap), spectral.minmax_scale(scaler, jnp.asarray(X)))
    return Classifier(spectral=sp, scaler=scaler, art=ap, memory=mem, median_width=median_width)


def recognition(c: Classifier, streams: Sequence[np.ndarray]) -> np.ndarray:
    """Per stream the fraction of its frames whose median-filtered label is a learned category
    (>= 0); NaN for a stream shorter than a window."""
    out = []
    for f in stream_features(c.spectral, streams):
        if not len(f):
            out.append(np.nan)
            continue
        lab = art.classify(c.art, c.memory, spectral.minmax_scale(c.scaler, jnp.asarray(f)))
        out.append(float(np.mean(np.asarray(art.median_filter(lab, c.median_width)) >= 0)))
    return np.asarray(out)


def classifier_score(c: Classifier, aligned_val, jammed_val) -> dict:
    """Mean recognised fraction of held-out aligned streams and rejected fraction of jammed ones,
    and their mean (``balanced``, the grid search's criterion)."""
    rec = float(np.nanmean(recognition(c, aligned_val)))
    rej = float(1.0 - np.nanmean(recognition(c, jammed_val)))
    return {"aligned_recognised": rec, "jammed_rejected": rej, "balanced": 0.5 * (rec + rej),
            "nodes": int(c.memory.n_nodes), "overflow": int(c.memory.overflow)}


def grid_search(aligned_train, aligned_val, jammed_val, *, windows: Sequence[int], overlaps: Sequence[float],
                pools: Sequence[int], rho_lb: Sequence[float], rho_ub: Sequence[float],
                art_params: art.DDVFAParams = art.DDVFAParams(), median_width: int = 5):
    """The grid search of uMPC-ART Sec. 4 over window, overlap (fraction of the window), pool size
    and the global/local vigilances (``rho_ub >= rho_lb`` only). Returns ``(best Classifier,
    rows)``: one dict per grid point with its :func:`classifier_score`, best first."""
    rows, best, best_score = [], None, -np.inf
    for w, ov, pool, lb, ub in itertools.product(windows, overlaps, pools, rho_lb, rho_ub):
        if ub < lb:
            continue
        hop = max(1, int(round(w * (1.0 - ov))))
        sp = spectral.SpectralParams(window=int(w), hop=hop, pool=int(pool))
        c = fit_classifier(sp, art_params.replace(rho_lb=float(lb), rho_ub=float(ub)), aligned_train, median_width)
        s = classifier_score(c, aligned_val, jammed_val)
        rows.append({"window": int(w), "overlap": float(ov), "pool": int(pool), "rho_lb": float(lb),
                     "rho_ub": float(ub), **s})
        if s["balanced"] > best_score:
            best, best_score = c, s["balanced"]
    rows.sort(key=lambda r: -r["balanced"])
    return best, rows


def fit_uncertainty(key, Z, ks: Sequence[int] = (1, 2, 3, 4), eps: float = 1e-3, quantile: float = 0.999,
                    reg: float = 1e-2):
    """GMM (K by BIC over ``ks``, covariance floor ``reg`` on the standardised data) on nominal
    data ``Z (N, 18)`` and its eq. 22 calibration; returns ``(Uncertainty, info)``."""
    Z = np.asarray(Z, np.float64)
    if Z.ndim != 2 or len(Z) < 2 * max(ks):
        raise ValueError(f"Z must be (N, D) with N >= {2 * max(ks)} samples, got {Z.shape}")
    loc, scale = Z.mean(0), Z.std(0)
    scale = np.where(scale > 1e-9, scale, 1.0)
    Zs = jnp.asarray((Z - loc) / scale, jnp.float32)
    k1, k2 = jax.random.split(key)
    g, k, bics = gmm_lib.select_k(k1, Zs, ks, reg=reg)
    calib = uncertainty.calibrate(k2, g, Zs, eps=eps, quantile=quantile)
    u = Uncertainty(gmm=g, calib=calib, loc=jnp.asarray(loc, jnp.float32), scale=jnp.asarray(scale, jnp.float32))
    return u, {"k": int(k), "reg": float(reg), "bic": {int(a): float(b) for a, b in bics.items()},
               "center": float(calib.center), "slope": float(calib.slope)}


def select_uncertainty(key, Z_train, Z_jammed, regs: Sequence[float], validate, **kw):
    """:func:`fit_uncertainty` on nominal data ``Z_train`` for every covariance floor in ``regs``,
    each scored by ``validate(u) -> fraction of closed-loop validation ticks with S < 1/2`` (the
    model in the loop: the compliance and the retraction react to S, so held-out recordings made
    without it overrate it) and by the fraction of jammed contact ``Z_jammed`` with ``S > 1/2``;
    the best mean of the two wins. Returns ``(Uncertainty, rows)``, best first."""
    rows, best = [], None
    for reg in regs:
        u, info = fit_uncertainty(key, Z_train, reg=float(reg), **kw)
        sc = jax.jit(jax.vmap(lambda z: cl_score(u, z)))
        jam = float(np.mean(np.asarray(sc(jnp.asarray(Z_jammed))) > 0.5)) if len(Z_jammed) else float("nan")
        nom = float(validate(u))
        row = {**info, "nominal_certain": nom, "jammed_uncertain": jam, "balanced": 0.5 * (nom + np.nan_to_num(jam))}
        rows.append(row)
        if best is None or row["balanced"] > best[1]["balanced"]:
            best = (u, row)
    rows.sort(key=lambda r: -r["balanced"])
    return best[0], rows


def placeholder_models(sp: spectral.SpectralParams, dim: int = 18) -> tuple[Classifier, Uncertainty]:
    """Untrained models for the assistive runs (their labels are constants and their stiffness
    fixed, so neither is read): an empty DDVFA and a unit GMM."""
    ap = art.DDVFAParams(dim=sp.n_features)
    c = Classifier(spectral=sp, scaler=spectral.MinMax(lo=jnp.zeros(sp.n_features), hi=jnp.ones(sp.n_features)),
                   art=ap, memory=art.init(ap))
    g = gmm_lib.GMM(weights=jnp.ones(1), means=jnp.zeros((1, dim)), covs=jnp.eye(dim)[None])
    u = Uncertainty(gmm=g, calib=uncertainty.Calibration(center=jnp.asarray(0.0), slope=jnp.asarray(0.0)),
                    loc=jnp.zeros(dim), scale=jnp.ones(dim))
    return c, u
