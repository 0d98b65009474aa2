"""Scores of a physical-intention detector against the simulated operator's ground truth (Energy
tanks Sec. V: which DoF the person meant to correct, how fast the robot noticed, and what it took
for an intention that was not one).

Inputs are per-tick boolean timelines ``(..., T, M)`` sampled every ``dt`` seconds: ``trigger``
(the detector's DoF mask, e.g. the tanks' ``h >= h_th``) and ``intent`` (``operator.step``'s).
Per world and DoF (``(..., M)``):

* ``intended``: the DoF was meant at some tick;
* ``detected``: intended, and triggered while meant or within ``grace_s`` after;
* ``latency_s``: from the first intended tick to the first such trigger (NaN if not detected);
* ``false_alarm``: a detection began (the trigger turned on) at a tick farther than ``grace_s``
  from every intended tick of that DoF (a task force, or a push on another DoF, taken for an
  intention). A trigger that stays on after an intention, as a tank's ``h >= h_th`` does while it
  drains, is that detection's tail, not a new one.

Tick-level counts (precision and recall of the trigger timeline) come from
:func:`cmpjax.eval.metrics.confusion`.
"""
from __future__ import annotations

import numpy as np

from cmpjax.eval import metrics


def intention_events(trigger, intent, dt: float, grace_s: float = 0.5) -> dict:
    """Event-level scores per world and DoF (module docstring): a dict of ``(..., M)`` arrays."""
    trig, want = np.asarray(trigger, bool), np.asarray(intent, bool)
    if trig.shape != want.shape or trig.ndim < 2:
        raise ValueError(f"trigger and intent must be (..., T, M) of one shape, got {trig.shape} and {want.shape}")
    if not dt > 0 or grace_s < 0:
        raise ValueError(f"need dt > 0 and grace_s >= 0, got dt={dt}, grace_s={grace_s}")
    T = trig.shape[-2]
    g = int(round(grace_s / dt))
    # near[t] = some intended tick in [t - g, t] (the window in which a trigger answers the intention),
    # far[t] = no intended tick in [t - g, t + g].
    c = np.concatenate([np.zeros_like(want[..., :1, :], int), np.cumsum(want, axis=-2)], axis=-2)
    idx = np.arange(T)
    count = lambda lo, hi: np.take(c, np.clip(hi, 0, T), axis=-2) - np.take(c, np.clip(lo, 0, T), axis=-2)
    near = count(idx - g, idx + 1) > 0
    far = far_from_intent(want, dt, grace_s)
    intended = want.any(axis=-2)
    hit = trig & near
    detected = intended & hit.any(axis=-2)
    onset = np.where(intended, np.argmax(want, axis=-2) * dt, np.nan)
    first = np.where(detected, np.argmax(hit, axis=-2) * dt, np.nan)
    return {"intended": intended, "detected": detected, "latency_s": first - onset,
            "false_alarm": (onsets(trig) & far).any(axis=-2), "ticks": metrics.confusion(want, trig, axis=-2)}


def onsets(trigger) -> np.ndarray:
    """``(..., T, M)`` bool: the ticks where ``trigger`` turns on (on now, off the tick before)."""
    trig = np.asarray(trigger, bool)
    before = np.concatenate([np.zeros_like(trig[..., :1, :]), trig[..., :-1, :]], axis=-2)
    return trig & ~before


def far_from_intent(intent, dt: float, grace_s: float) -> np.ndarray:
    """``(..., T, M)`` bool: no intended tick of the DoF within ``grace_s`` either side."""
    want = np.asarray(intent, bool)
    T = want.shape[-2]
    g = int(round(grace_s / dt))
    c = np.concatenate([np.zeros_like(want[..., :1, :], int), np.cumsum(want, axis=-2)], axis=-2)
    idx = np.arange(T)
    lo, hi = np.clip(idx - g, 0, T), np.clip(idx + g + 1, 0, T)
    return (np.take(c, hi, axis=-2) - np.take(c, lo, axis=-2)) == 0


def tune_thresholds(force, intent, dt: float, grace_s: float = 0.5, quantiles=None) -> tuple[np.ndarray, np.ndarray]:
    """Per-DoF force thresholds tuned on validation trials: ``F_th (M,)`` and its score ``(M,)``.

    A DoF that was meant somewhere gets the threshold on ``|force|`` that maximises the number of
    intentions detected minus false alarms (:func:`intention_events` of the trigger
    ``|force| > F_th``, over the trials), ties to the smaller (earlier) one; candidates are quantiles
    of ``|force|`` over the ticks and the midpoints between them (so a gap between task forces and
    pushes gets a threshold in its middle). A DoF never meant gets the largest ``|force|`` seen on it,
    times 1.05: no validation trial would have triggered it.

    Args:
      force: ``(B, T, M)`` sensed wrench [N, Nm]. intent: ``(B, T, M)`` bool.

    Raises:
      ValueError: shapes that differ, or a non-finite force.
    """
    f, want = np.abs(np.asarray(force, float)), np.asarray(intent, bool)
    if f.shape != want.shape or f.ndim != 3:
        raise ValueError(f"force and intent must be (B, T, M) of one shape, got {f.shape} and {want.shape}")
    if not np.isfinite(f).all():
        raise ValueError("tune_thresholds: the validation force contains non-finite values")
    q = np.linspace(0.5, 0.999, 60) if quantiles is None else np.asarray(quantiles)
    M = f.shape[-1]
    F_th, score = np.zeros(M), np.zeros(M)
    for m in range(M):
        if not want[..., m].any():
            F_th[m], score[m] = 1.05 * f[..., m].max() + 1e-9, 0.0
            continue
        best = (-np.inf, 0.0)
        c0 = np.unique(np.quantile(f[..., m], q))
        for c in np.unique(np.concatenate([c0, 0.5 * (c0[1:] + c0[:-1])])):
            ev = intention_events(f[..., m:m + 1] > c, want[..., m:m + 1], dt, grace_s)
            s_ = float(ev["detected"].sum() - ev["false_alarm"].sum())
            if s_ > best[0]:
                best = (s_, float(c))
        score[m], F_th[m] = best
    return F_th, score
