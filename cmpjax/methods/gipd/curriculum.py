"""Failure-driven timing curriculum and visual timing predictors (GIPD Sec. III-A, IV-A, Table II).

Two binary classifiers act on the policy observation history ``O_t`` (eq. 2): the
admittance-required predictor ``A`` and the completion predictor ``Z`` (small flax MLPs trained with
optax, class-balanced). Their dense labels come from the Failed -> Nice Try -> Successful
progression:

1. Stage 0 (direct replays, all "Failed"): task-level interval labels. The failure frontier is the
   first *persistent* stall / slip / loss event (recorded boolean event flags per frame, persisting
   at least ``persist`` frames); frames in ``[frontier - lead, frontier)`` need admittance (1),
   earlier frames do not (0), the post-failure suffix is discarded and frames within ``margin`` of
   the interval onset are ambiguous and excluded. These fit ``M0``.
2. Stage k >= 1: rollouts executed with the frozen predecessor ``M_{k-1}`` are labelled by it. Its
   predictions are accepted only before the rollout's own failure frontier, away (``margin``) from
   predicted transitions and outside an uncertainty band ``|p - threshold| < band``; a failed or
   Nice Try rollout additionally contributes its own failure interval (positive). ``M_k`` is fit on
   all labels so far.
3. Completion: ``Z = 1`` on the final frames of successful episodes (from a recorded completion
   frame, or the last ``n_final`` frames), ``0`` before them (with a ``margin`` gap) and on the
   pre-failure frames of unsuccessful ones.

**Contact-phase labels** (used when the rollouts carry per-frame ``progress``; see
:func:`label_rollouts` and :func:`contact_phase`). Labelling only the interval before a failure
marks the same contact phase 1 in a failing replay and 0 in a succeeding one, so ``A`` learns
"doomed replay" rather than "contact phase that needs correction". Instead the failure intervals
(``[frontier - lead, frontier)``, restricted to frames after the tool first touched the object) of
all failing rollouts so far are read in task-progress terms: their progress range
``[p_lo, p_hi]`` is the phase where the nominal motion loses the task without correction. Every
rollout, failing or succeeding, is then labelled ``A = 1`` on its *engaged* frames (contact seen
since the start) whose progress lies in that range, ``A = 0`` elsewhere and from its success event
on; each failing rollout's own failure interval lies inside the phase by construction. Later
stages keep the frozen predecessor: where the recorded events say nothing (outside the phase,
before completion) its certain predictions are the labels; inside the phase and after the success
event the events decide. Rollouts that reached the success event and failed afterwards (not terminated)
are *termination* failures: they add no failure interval, and their frames from the success event
on are discarded. With a frozen completion model as well (``run_curriculum(..., with_z=True)``)
the curriculum rollouts also terminate on ``Z``.

Why this reading (a reconstruction; the paper only says "time intervals immediately before replay
failure are marked as requiring admittance" and that frozen stage models propagate them): the
classifier sees the task state (object pose), not time or the rollout's fate, so the label must
be a function of the task state. Progress is that state in one number, and the same across object
placements and replay speeds where time is not; engagement separates the approach (progress 0, no
correction possible) from early contact (progress still ~0, support already needed). The range is
the span (min, max) of all failure intervals, so no failing rollout's own annotated interval is
ever contradicted, and it widens as later stages fail further on (the task prefix is extended).

Everything is generic over tasks: episodes are padded arrays ``(E, T, ...)`` with a frame-validity
mask ``valid (E, T)``; events are ``(E, T, K)`` booleans; outcomes ``(E,)`` ints
(:data:`FAILED`, :data:`NICE_TRY`, :data:`SUCCESS`). The frame-label functions are pure ``jnp``.
Constants are reconstructions (the paper gives none) and all configurable in
:class:`CurriculumConfig`.
"""
from __future__ import annotations

from typing import Callable, List, Sequence, Tuple

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from cmpjax._checks import positive

FAILED, NICE_TRY, SUCCESS = 0, 1, 2


# ----------------------------------------------------------------------------------------------
# Observation histories
# ----------------------------------------------------------------------------------------------
def history_windows(obs, h_o: int):
    """Observation history ``O_t = {o_{t-h_o+1}, ..., o_t}`` for every frame (GIPD eq. 2).

    Args:
      obs: ``(..., T, D)`` per-frame observations (time axis ``-2``).
      h_o: history length (static); frames before the start repeat ``o_0``.
    Returns:
      ``(..., T, h_o, D)``, oldest first.
    """
    obs = jnp.asarray(obs)
    if obs.ndim < 2:
        raise ValueError(f"obs must have shape (..., T, D), got {obs.shape}")
    if int(h_o) < 1:
        raise ValueError(f"h_o must be >= 1, got {h_o!r}")
    T = obs.shape[-2]
    idx = jnp.clip(jnp.arange(T)[:, None] + jnp.arange(-int(h_o) + 1, 1)[None, :], 0, T - 1)
    return jnp.take(obs, idx, axis=-2)


# ----------------------------------------------------------------------------------------------
# Frame labels from task events
# ----------------------------------------------------------------------------------------------
def _run_lengths_ahead(flags):
    """Length of the run of True starting at each frame, ``(..., T)`` int (0 where False)."""
    def body(carry, f):
        c = jnp.where(f, carry + 1, 0)
        return c, c
    f = jnp.moveaxis(flags, -1, 0)[::-1]
    _, runs = jax.lax.scan(body, jnp.zeros(f.shape[1:], jnp.int32), f)
    return jnp.moveaxis(runs[::-1], 0, -1)


def failure_frontier(events, valid, persist: int):
    """First frame of the first persistent stall / slip / loss event of each episode.

    Args:
      events: ``(..., T)`` or ``(..., T, K)`` boolean event flags (K event types).
      valid: ``(..., T)`` frame mask (padding False; events there are ignored).
      persist: an event counts once it holds for at least ``persist`` consecutive valid frames.
    Returns:
      ``(...,)`` int32 frontier; episodes without a persistent event get their length
      ``sum(valid)``.
    """
    positive("persist", persist)
    valid = jnp.asarray(valid, bool)
    ev = jnp.asarray(events, bool)
    if ev.ndim == valid.ndim:
        ev = ev[..., None]
    ev = ev & valid[..., None]
    runs = _run_lengths_ahead(jnp.moveaxis(ev, -1, -2))          # (..., K, T)
    onset = jnp.any(runs >= int(persist), axis=-2)                # (..., T)
    T = valid.shape[-1]
    length = jnp.sum(valid, -1).astype(jnp.int32)
    first = jnp.min(jnp.where(onset, jnp.arange(T), T), -1).astype(jnp.int32)
    return jnp.minimum(first, length)


def _frames(T):
    return jnp.arange(T)


def interval_labels(start, frontier, lengths, T: int, margin: int):
    """Stage-0 admittance labels from an interval annotation (GIPD Sec. III-A).

    Args:
      start: ``(E,)`` first frame that needs admittance (e.g. ``frontier - lead``).
      frontier: ``(E,)`` failure frontier (end of the interval, exclusive); ``>= length`` means the
        episode did not fail and gets no positive interval.
      lengths: ``(E,)`` valid frames per episode. T: padded length (static). margin: frames on
        either side of ``start`` excluded as ambiguous.
    Returns:
      ``(labels (E, T) bool, mask (E, T) bool)``; the post-failure suffix and padding are masked.
    """
    t = _frames(T)[None, :]
    start, frontier, lengths = (jnp.asarray(a)[:, None] for a in (start, frontier, lengths))
    failed = frontier < lengths
    start = jnp.clip(start, 0, frontier)
    labels = failed & (t >= start) & (t < frontier)
    ambiguous = failed & (t >= start - margin) & (t < start + margin)
    mask = (t < jnp.minimum(frontier, lengths)) & ~ambiguous
    return labels, mask


def _near_transition(pred, margin: int):
    """Frames within ``margin`` of a change of ``pred (E, T)``: t in [tr - margin, tr + margin)."""
    E, T = pred.shape
    t = _frames(T)[None, :]
    trans = jnp.concatenate([jnp.zeros((E, 1), bool), pred[:, 1:] != pred[:, :-1]], -1)
    last = jax.lax.cummax(jnp.where(trans, t, -T - margin - 1), axis=1)
    nxt = jnp.flip(jax.lax.cummin(jnp.flip(jnp.where(trans, t, 2 * T + margin + 1), -1), axis=1), -1)
    return (t < last + margin) | (t >= nxt - margin)


def propagate_labels(prob, frontier, lengths, *, lead: int, margin: int, band: float,
                     threshold: float = 0.5):
    """Dense admittance labels for a later rollout from a frozen predecessor (GIPD Sec. III-A).

    Args:
      prob: ``(E, T)`` predecessor probabilities ``A`` on the rollout's frames.
      frontier: ``(E,)`` failure frontier of each rollout (``>= length`` if it did not fail).
      lengths: ``(E,)`` valid frames. lead: failure interval length (frames) labelled positive
        before a frontier. margin: frames excluded around predicted transitions and around the
        failure-interval onset. band: predictions with ``|p - threshold| < band`` are uncertain.
    Returns:
      ``(labels, mask)`` ``(E, T)`` bool: accepted predictions before the frontier, the failure
      interval ``[frontier - lead, frontier)`` as positives, post-failure suffix discarded.
    """
    prob = jnp.asarray(prob)
    E, T = prob.shape
    frontier = jnp.asarray(frontier)
    lengths = jnp.asarray(lengths)
    f_lab, f_mask = interval_labels(frontier - lead, frontier, lengths, T, margin)
    pred = prob >= threshold
    certain = jnp.abs(prob - threshold) >= band
    accept = certain & ~_near_transition(pred, margin) & ~f_lab
    mask = f_mask & (f_lab | accept)          # f_mask: pre-frontier, not padding, not ambiguous
    labels = (f_lab | pred) & mask
    return labels, mask


def completion_labels(outcome, frontier, lengths, T: int, *, n_final: int, margin: int,
                      complete_frame=None, window: int = 0):
    """Completion labels (GIPD Sec. III-A, IV-A).

    Successful episodes: ``Z = 1`` from ``complete_frame`` (default ``length - n_final``) to the end,
    ``0`` before it, excluding ``margin`` frames before the onset; ``window > 0`` keeps only the
    first ``window`` complete frames (later ones are excluded, not negative). Other episodes:
    ``Z = 0`` on frames before their failure frontier (post-failure suffix discarded).

    Returns ``(labels, mask)`` ``(E, T)`` bool.
    """
    t = _frames(T)[None, :]
    success = (jnp.asarray(outcome) == SUCCESS)[:, None]
    lengths = jnp.asarray(lengths)[:, None]
    onset = lengths - n_final if complete_frame is None else jnp.asarray(complete_frame)[:, None]
    onset = jnp.clip(onset, 0, lengths)
    end = lengths if int(window) <= 0 else jnp.minimum(lengths, onset + int(window))
    labels = success & (t >= onset) & (t < end)
    s_mask = (t < end) & ~((t >= onset - margin) & (t < onset))
    f_mask = t < jnp.minimum(jnp.asarray(frontier)[:, None], lengths)
    return labels, jnp.where(success, s_mask, f_mask)


def engaged_frames(contact, valid):
    """Frames at or after the first tool-object contact, ``(E, T)`` bool (``contact`` None: every
    valid frame). Engagement, not instantaneous contact: the loss of support before a failure is
    part of the phase that needs correction."""
    valid = jnp.asarray(valid, bool)
    if contact is None:
        return valid
    c = jnp.asarray(contact, bool) & valid
    return (jnp.cumsum(c.astype(jnp.int32), axis=-1) > 0) & valid


def failure_intervals(frontier, lengths, engaged, lead: int, admit_fail):
    """Frames ``[frontier - lead, frontier)`` of the admittance failures (``admit_fail (E,)``),
    restricted to engaged frames, ``(E, T)`` bool."""
    E, T = engaged.shape
    t = _frames(T)[None, :]
    fr = jnp.asarray(frontier)[:, None]
    inside = (t >= fr - lead) & (t < jnp.minimum(fr, jnp.asarray(lengths)[:, None]))
    return inside & engaged & jnp.asarray(admit_fail, bool)[:, None]


def contact_phase(progress, intervals):
    """Progress range ``(p_lo, p_hi)`` spanned by the failure-interval frames ``intervals (E, T)``
    (over every episode given); ``p_lo > p_hi`` (``+inf, -inf``) when there is none."""
    progress = jnp.asarray(progress, jnp.float32)
    lo = jnp.min(jnp.where(intervals, progress, jnp.inf))
    hi = jnp.max(jnp.where(intervals, progress, -jnp.inf))
    return lo, hi


def phase_labels(progress, engaged, end, lo, hi, margin: int):
    """Contact-phase admittance labels: ``A = 1`` on engaged frames with ``p_lo <= progress <=
    p_hi``, ``0`` on the other frames before ``end (E,)`` (exclusive; the post-failure suffix is
    discarded); frames within ``margin`` of a label change are ambiguous and excluded.

    Returns ``(labels, mask)`` ``(E, T)`` bool."""
    progress = jnp.asarray(progress, jnp.float32)
    E, T = progress.shape
    t = _frames(T)[None, :]
    kept = t < jnp.asarray(end)[:, None]
    lab = engaged & (progress >= lo) & (progress <= hi)
    # Transitions of the phase itself (not the end of the kept prefix) are ambiguous.
    ambiguous = _near_transition(lab, margin) if margin > 0 else jnp.zeros_like(lab)
    mask = kept & ~ambiguous
    return lab & mask, mask


# ----------------------------------------------------------------------------------------------
# Timing classifiers
# ----------------------------------------------------------------------------------------------
class TimingMLP(nn.Module):
    """MLP logit head on a flattened observation history ``(..., h_o * D)``."""
    hidden: Tuple[int, ...] = (64, 64)

    @nn.compact
    def __call__(self, x):
        for h in self.hidden:
            x = nn.gelu(nn.Dense(h)(x))
        return nn.Dense(1)(x)[..., 0]


@struct.dataclass
class FitConfig:
    """Classifier training settings (static). ``class_weight``: "balanced" (sklearn's rule
    ``N / (2 N_c)``) or "none"."""
    hidden: Tuple[int, ...] = struct.field(pytree_node=False, default=(64, 64))
    steps: int = struct.field(pytree_node=False, default=400)
    batch_size: int = struct.field(pytree_node=False, default=256)
    learning_rate: float = struct.field(pytree_node=False, default=3e-3)
    weight_decay: float = struct.field(pytree_node=False, default=1e-4)
    class_weight: str = struct.field(pytree_node=False, default="balanced")


@struct.dataclass
class TimingClassifier:
    """A trained predictor: flax ``params`` plus the train-split feature ``mean``/``std`` ``(F,)``
    (saved with the model) and the MLP widths."""
    params: dict
    mean: jnp.ndarray
    std: jnp.ndarray
    hidden: Tuple[int, ...] = struct.field(pytree_node=False, default=(64, 64))


def _flat(hist):
    hist = jnp.asarray(hist)
    return hist.reshape(hist.shape[:-2] + (-1,))


def predict_logits(clf: TimingClassifier, hist):
    """Logits for histories ``(..., h_o, D)`` -> ``(...)``."""
    x = (_flat(hist) - clf.mean) / clf.std
    return TimingMLP(clf.hidden).apply({"params": clf.params}, x)


def predict_proba(clf: TimingClassifier, hist):
    """Probabilities ``A`` or ``Z`` in [0, 1] for histories ``(..., h_o, D)`` -> ``(...)``."""
    return jax.nn.sigmoid(predict_logits(clf, hist))


def class_weights(labels, mask, mode: str = "balanced"):
    """Per-class weights ``(w_neg, w_pos)``: ``N / (2 N_c)`` ("balanced") or ``(1, 1)``."""
    if mode not in ("balanced", "none"):
        raise ValueError(f"class_weight must be 'balanced' or 'none', got {mode!r}")
    y = np.asarray(labels, bool)[np.asarray(mask, bool)]
    if mode == "none" or y.size == 0:
        return 1.0, 1.0
    n, n_pos = y.size, int(y.sum())
    w = lambda c: n / (2.0 * c) if c > 0 else 0.0
    return w(n - n_pos), w(n_pos)


@jax.jit
def _train(key, xn, y, w, n, config: FitConfig):
    """Jitted training loop; ``xn``/``y``/``w`` are padded to a bucket size, the first ``n`` rows
    are real (minibatches are drawn from those only)."""
    model = TimingMLP(tuple(config.hidden))
    k_init, k_batch = jax.random.split(key)
    params = model.init(k_init, xn[:1])["params"]
    sched = optax.cosine_decay_schedule(config.learning_rate, config.steps)
    opt = optax.adamw(sched, weight_decay=config.weight_decay)
    bs = config.batch_size

    def loss_fn(p, idx):
        logit = model.apply({"params": p}, xn[idx])
        return jnp.sum(w[idx] * optax.sigmoid_binary_cross_entropy(logit, y[idx])) / jnp.sum(w[idx])

    def body(carry, k):
        p, s = carry
        idx = jax.random.randint(k, (bs,), 0, n)
        loss, g = jax.value_and_grad(loss_fn)(p, idx)
        upd, s = opt.update(g, s, p)
        return (optax.apply_updates(p, upd), s), loss

    (params, _), losses = jax.lax.scan(body, (params, opt.init(params)),
                                       jax.random.split(k_batch, config.steps))
    return params, losses


def fit_classifier(key, hist, labels, mask, config: FitConfig = FitConfig()):
    """Train a timing predictor on masked frames (optax AdamW with cosine decay, class-weighted
    sigmoid BCE, minibatches drawn uniformly from the scored frames).

    Args:
      key: PRNG key. hist: ``(..., h_o, D)`` histories; labels, mask: ``(...)`` bool (host arrays;
        masked frames are dropped before training). Deterministic given ``key``.
    Returns:
      ``(TimingClassifier, losses (steps,))``.
    Raises:
      ValueError: no scored frame.
    """
    x = np.asarray(_flat(hist), np.float32)
    m = np.asarray(mask, bool).reshape(-1)
    x = x.reshape(-1, x.shape[-1])[m]
    y = np.asarray(labels, bool).reshape(-1)[m].astype(np.float32)
    n = y.size
    if n == 0:
        raise ValueError("fit_classifier needs at least one frame with mask == True")
    w_neg, w_pos = class_weights(y, np.ones_like(y, bool), config.class_weight)
    w = np.where(y > 0, w_pos, w_neg).astype(np.float32)
    mean = x.mean(0)
    std = x.std(0) + 1e-6
    # Pad to a power-of-two bucket so stages of similar size share one compilation.
    cap = 1 << max(int(np.ceil(np.log2(n))), 4)
    pad = lambda a: np.concatenate([a, np.zeros((cap - n,) + a.shape[1:], a.dtype)], 0)
    cfg = config.replace(batch_size=min(int(config.batch_size), n))
    params, losses = _train(key, jnp.asarray(pad((x - mean) / std)), jnp.asarray(pad(y)),
                            jnp.asarray(pad(w)), jnp.asarray(n, jnp.int32), cfg)
    return TimingClassifier(params=params, mean=jnp.asarray(mean), std=jnp.asarray(std),
                            hidden=tuple(config.hidden)), losses


# ----------------------------------------------------------------------------------------------
# Curriculum progression
# ----------------------------------------------------------------------------------------------
@struct.dataclass
class CurriculumConfig:
    """Label-logic constants (frames, reconstructions): ``h_o`` history length; ``persist`` event
    persistence; ``lead`` failure-interval length; ``margin`` ambiguous frames; ``band`` uncertainty
    band and ``threshold`` of predecessor predictions; ``n_final`` completion frames of a success
    without a recorded success event; ``z_margin`` frames excluded before completion onset;
    ``z_window`` complete frames kept from the success event on (0: all to the end)."""
    h_o: int = struct.field(pytree_node=False, default=2)
    persist: int = struct.field(pytree_node=False, default=3)
    lead: int = struct.field(pytree_node=False, default=10)
    margin: int = struct.field(pytree_node=False, default=2)
    band: float = struct.field(pytree_node=False, default=0.2)
    threshold: float = struct.field(pytree_node=False, default=0.5)
    n_final: int = struct.field(pytree_node=False, default=10)
    z_margin: int = struct.field(pytree_node=False, default=2)
    z_window: int = struct.field(pytree_node=False, default=0)


@struct.dataclass
class Rollouts:
    """A batch of episodes (padded): ``obs (E, T, D)``, ``valid (E, T)``, ``events (E, T, K)``
    (stall / slip / loss ... flags), ``outcome (E,)`` (FAILED / NICE_TRY / SUCCESS) and optional
    ``complete_frame (E,)`` (first frame of the recorded success event; -1 = none: a success then
    uses its last ``n_final`` frames). Optional ``progress (E, T)`` task progress in [0, 1] (given:
    contact-phase admittance labels, see the module docstring) and ``contact (E, T)`` bool
    tool-object contact (None: every valid frame counts as engaged)."""
    obs: jnp.ndarray
    valid: jnp.ndarray
    events: jnp.ndarray
    outcome: jnp.ndarray
    complete_frame: jnp.ndarray = None
    progress: jnp.ndarray = None
    contact: jnp.ndarray = None


@struct.dataclass
class StageLabels:
    """Labels of one batch: ``a``/``a_mask`` admittance, ``z``/``z_mask`` completion, ``frontier``
    ``(E,)`` (end of the labelled prefix) and the histories ``hist (E, T, h_o, D)`` they belong to;
    ``phase`` ``(2,)`` the contact-phase progress range used (contact-phase labels only)."""
    hist: jnp.ndarray
    a: jnp.ndarray
    a_mask: jnp.ndarray
    z: jnp.ndarray
    z_mask: jnp.ndarray
    frontier: jnp.ndarray
    phase: jnp.ndarray = None


def _complete_frame(batch: Rollouts, E: int):
    cf = batch.complete_frame
    return jnp.full((E,), -1, jnp.int32) if cf is None else jnp.asarray(cf, jnp.int32)


def episode_frontiers(batch: Rollouts, cfg: CurriculumConfig):
    """Per-episode ends of the labelled prefix for contact-phase labels.

    Returns ``(lengths, frontier, admit_fail, term_fail)`` ``(E,)``: a success keeps every frame
    (``frontier = length``: a recovered transient event was no failure); a rollout that reached its
    success event (``complete_frame >= 0``) and failed afterwards is a *termination* failure
    (``frontier = complete_frame``, no failure interval); any other persistent event is an
    admittance failure at its frontier (:func:`failure_frontier`)."""
    valid = jnp.asarray(batch.valid, bool)
    E = valid.shape[0]
    lengths = jnp.sum(valid, -1).astype(jnp.int32)
    raw = failure_frontier(batch.events, valid, cfg.persist)
    success = jnp.asarray(batch.outcome) == SUCCESS
    cf = _complete_frame(batch, E)
    term_fail = ~success & (cf >= 0) & (raw >= cf)
    frontier = jnp.where(success, lengths, jnp.where(term_fail, cf, raw))
    admit_fail = ~success & ~term_fail & (raw < lengths)
    return lengths, frontier, admit_fail, term_fail


def batch_phase(batch: Rollouts, cfg: CurriculumConfig):
    """Contact-phase progress range ``(p_lo, p_hi)`` of one batch's admittance failures
    (:func:`contact_phase`; ``+inf, -inf`` if none failed)."""
    lengths, frontier, admit_fail, _ = episode_frontiers(batch, cfg)
    engaged = engaged_frames(batch.contact, batch.valid)
    return contact_phase(batch.progress, failure_intervals(frontier, lengths, engaged, cfg.lead, admit_fail))


def pooled_phase(batches: Sequence[Rollouts], cfg: CurriculumConfig):
    """Contact phase over several batches (the union of their failure intervals), ``(2,)``."""
    ranges = [jax.jit(batch_phase)(b, cfg) for b in batches]
    lo = min(float(r[0]) for r in ranges)
    hi = max(float(r[1]) for r in ranges)
    return jnp.asarray([lo, hi], jnp.float32)


def _label_phase(batch: Rollouts, cfg: CurriculumConfig, predecessor, phase):
    """Contact-phase labels (module docstring): events decide inside the phase, the frozen
    predecessor's certain predictions outside it (stage >= 1); completion from the success event."""
    valid = jnp.asarray(batch.valid, bool)
    E, T = valid.shape
    lengths, frontier, admit_fail, term_fail = episode_frontiers(batch, cfg)
    engaged = engaged_frames(batch.contact, valid)
    if phase is None:
        phase = jnp.stack(contact_phase(batch.progress, failure_intervals(frontier, lengths, engaged, cfg.lead,
                                                                         admit_fail)))
    phase = jnp.asarray(phase, jnp.float32)
    end = jnp.minimum(frontier, lengths)
    hist = history_windows(batch.obs, cfg.h_o)
    a, a_mask = phase_labels(batch.progress, engaged, end, phase[0], phase[1], cfg.margin)
    cf = _complete_frame(batch, E)
    # From the recorded success event on the task is complete: no admittance (an event, like the
    # phase; the executor's gate is off by (1 - Z) there anyway).
    complete = (cf[:, None] >= 0) & (_frames(T)[None, :] >= cf[:, None])
    a = a & ~complete
    if predecessor is not None:
        prob = predict_proba(predecessor, hist)
        pred = prob >= cfg.threshold
        accept = (jnp.abs(prob - cfg.threshold) >= cfg.band) & ~_near_transition(pred, cfg.margin)
        decided = a | complete                       # frames the recorded events label
        outside = a_mask & ~decided
        a_mask = a_mask & (decided | accept)
        a = a | (outside & accept & pred)
    onset = jnp.where(cf >= 0, cf, lengths - cfg.n_final)
    z_end = jnp.where(term_fail, cf - cfg.z_margin, frontier)
    z, z_mask = completion_labels(batch.outcome, z_end, lengths, T, n_final=cfg.n_final, margin=cfg.z_margin,
                                  complete_frame=onset, window=cfg.z_window)
    return StageLabels(hist=hist, a=a & valid, a_mask=a_mask & valid, z=z & valid, z_mask=z_mask & valid,
                       frontier=end, phase=phase)


def label_rollouts(batch: Rollouts, cfg: CurriculumConfig, predecessor: TimingClassifier = None, phase=None):
    """Labels for one batch.

    With per-frame ``batch.progress``: contact-phase labels (module docstring) over the progress
    range ``phase (2,)`` (default: this batch's own failures; :func:`pooled_phase` pools stages).
    Without: stage-0 interval labels when ``predecessor`` is None, else the frozen predecessor's
    accepted predictions (:func:`propagate_labels`). Completion labels always."""
    if batch.progress is not None:
        return _label_phase(batch, cfg, predecessor, phase)
    valid = jnp.asarray(batch.valid, bool)
    E, T = valid.shape
    lengths = jnp.sum(valid, -1).astype(jnp.int32)
    frontier = failure_frontier(batch.events, valid, cfg.persist)
    hist = history_windows(batch.obs, cfg.h_o)
    if predecessor is None:
        a, a_mask = interval_labels(frontier - cfg.lead, frontier, lengths, T, cfg.margin)
    else:
        prob = predict_proba(predecessor, hist)
        a, a_mask = propagate_labels(prob, frontier, lengths, lead=cfg.lead, margin=cfg.margin,
                                     band=cfg.band, threshold=cfg.threshold)
    cf = None
    if batch.complete_frame is not None:
        cf = jnp.where(jnp.asarray(batch.complete_frame) >= 0, batch.complete_frame, lengths - cfg.n_final)
    z, z_mask = completion_labels(batch.outcome, frontier, lengths, T, n_final=cfg.n_final,
                                  margin=cfg.z_margin, complete_frame=cf, window=cfg.z_window)
    return StageLabels(hist=hist, a=a, a_mask=a_mask & valid, z=z, z_mask=z_mask & valid,
                       frontier=frontier)


def _concat(stages: Sequence[StageLabels], name: str):
    flat = lambda a: np.asarray(a).reshape((-1,) + np.asarray(a).shape[2:])
    return np.concatenate([flat(getattr(s, name)) for s in stages], 0)


def fit_on_labels(key, stages: Sequence[StageLabels], target: str, config: FitConfig = FitConfig()):
    """Fit ``"a"`` (admittance) or ``"z"`` (completion) on the union of the given stages' labels."""
    if target not in ("a", "z"):
        raise ValueError(f"target must be 'a' or 'z', got {target!r}")
    return fit_classifier(key, _concat(stages, "hist"), _concat(stages, target),
                          _concat(stages, target + "_mask"), config)


@struct.dataclass
class CurriculumResult:
    """``a_models``: M0, M1, ... (one per stage); ``z_model`` the completion predictor (all stages);
    ``labels`` per stage; ``batches`` the rollouts of each stage; ``z_models`` the completion
    predictors that gated stages 1, 2, ... (``with_z`` only); ``phase`` ``(2,)`` the final
    contact-phase progress range (contact-phase labels only)."""
    a_models: List[TimingClassifier] = struct.field(pytree_node=False)
    z_model: TimingClassifier = struct.field(pytree_node=False)
    labels: List[StageLabels] = struct.field(pytree_node=False)
    batches: List[Rollouts] = struct.field(pytree_node=False)
    z_models: List[TimingClassifier] = struct.field(pytree_node=False, default=None)
    phase: jnp.ndarray = struct.field(pytree_node=False, default=None)


def run_curriculum(key, initial: Rollouts, rollout_fn: Callable[..., Rollouts],
                   n_stages: int, cfg: CurriculumConfig = CurriculumConfig(),
                   fit: FitConfig = FitConfig(), with_z: bool = False) -> CurriculumResult:
    """Failed -> Nice Try -> Successful progression (GIPD Sec. III-A, Fig. 2).

    Stage 0 labels ``initial`` (direct replays) from their events and fits M0. For
    ``k = 1..n_stages-1`` the caller's ``rollout_fn(k, M_{k-1})`` (``with_z``:
    ``rollout_fn(k, M_{k-1}, Z_{k-1})``, with ``Z_{k-1}`` the completion predictor fit on stages
    ``0..k-1``) executes new rollouts with the frozen predecessors gating the executor (e.g. a
    simulator); they are labelled by ``M_{k-1}`` and ``M_k`` is fit on all labels so far. Finally
    the completion predictor is fit on all stages.

    Contact-phase labels (rollouts with ``progress``): the phase is pooled over the failures of
    every stage so far (:func:`pooled_phase`) and all stages are relabelled with it (each with its
    own frozen predecessor), so one phase means one label in every rollout.
    """
    keys = jax.random.split(key, n_stages + 1)
    label = jax.jit(label_rollouts)
    phase_mode = initial.progress is not None
    batches, preds = [initial], [None]

    def relabel(labels):
        if not phase_mode:
            return labels + [label(batches[-1], cfg, preds[-1])]
        ph = pooled_phase(batches, cfg)
        return [label(b, cfg, m, ph) for b, m in zip(batches, preds)]

    labels = relabel([])
    models = [fit_on_labels(keys[0], labels, "a", fit)[0]]
    z_models = []
    for k in range(1, n_stages):
        if with_z:
            z_models.append(fit_on_labels(jax.random.fold_in(keys[-1], k), labels, "z", fit)[0])
            batch = rollout_fn(k, models[-1], z_models[-1])
        else:
            batch = rollout_fn(k, models[-1])
        batches.append(batch)
        preds.append(models[-1])
        labels = relabel(labels)
        models.append(fit_on_labels(keys[k], labels, "a", fit)[0])
    z_model = fit_on_labels(keys[-1], labels, "z", fit)[0]
    return CurriculumResult(a_models=models, z_model=z_model, labels=labels, batches=batches,
                            z_models=z_models if with_z else None,
                            phase=labels[-1].phase if phase_mode else None)
