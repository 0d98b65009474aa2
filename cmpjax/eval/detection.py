"""Scores of a physical-intention detector against the simulated operator's ground truth (Energy
tanks Sec. V: which DoF the person meant to correct, how fast the robot noticed, and what it took
for an intention that was not one).

Inputs are per-tick boolean timelines ``(..., T, M)`` sampled every ``dt`` seconds: ``trigger``
(the detector's DoF mask, e.g. the tanks' ``h >= h_th``) and ``intent`` (``operator.step``'s).
Per world and DoF (``(..., M)``):

* ``intended``: the DoF was meant at some tick;
* ``detected``: intended, and triggered while meant or within ``grace_s`` after;
* ``latency_s``: from the first intended tick to the first such trigger (NaN if not detected);
* ``false_alarm``: triggered at a tick farther than ``grace_s`` from every intended tick of that
  DoF (a task force, or a push on another DoF, taken for an intention).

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
    far = count(idx - g, idx + g + 1) == 0
    intended = want.any(axis=-2)
    hit = trig & near
    detected = intended & hit.any(axis=-2)
    onset = np.where(intended, np.argmax(want, axis=-2) * dt, np.nan)
    first = np.where(detected, np.argmax(hit, axis=-2) * dt, np.nan)
    return {"intended": intended, "detected": detected, "latency_s": first - onset,
            "false_alarm": (trig & far).any(axis=-2), "ticks": metrics.confusion(want, trig, axis=-2)}
