"""GIPD timing labels mean what the paper says (Sec. III-A, IV "Curriculum and training data").

Hand-built rollouts with known contact phases, against independent truth:

* admittance marks the *contact phase* that needs correction in failing and succeeding rollouts
  alike (the same phase gets the same label), not "this replay is doomed";
* Nice Try is a failure that got further than the replays' failure frontier;
* completion is labelled from the recorded success event, and the frozen completion model reaches
  the curriculum rollouts;
* pre-contact direction labels are the settled contact direction, not the window transient of the
  first valid frame.
"""
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cmpjax.methods.gipd import curriculum as C
from cmpjax.methods.gipd import labels as L
from cmpjax.methods.gipd import pipeline as P
from cmpjax.methods.gipd.config import GIPDConfig
from cmpjax.methods.gipd.episodes import Episodes

T = 40
ONSET, F_FAIL = 10, 26        # contact onset; the failing rollout's contact-loss frontier
CFG = C.CurriculumConfig(h_o=2, persist=1, lead=16, margin=1, n_final=4, z_margin=1, z_window=0)


def _progress(rise_to=1.0, success_at=None, fall_at=None):
    """Progress: 0 until contact, linear rise from ONSET+2 to ``rise_to`` at frame 30, latched 1
    from ``success_at``; after ``fall_at`` it falls back to 0 (the box drops)."""
    t = np.arange(T)
    p = np.clip((t - ONSET - 2) / (30 - ONSET - 2), 0, 1) * rise_to
    if fall_at is not None:
        p = np.where(t >= fall_at, np.maximum(p[fall_at] - 0.1 * (t - fall_at + 1), 0.0), p)
    if success_at is not None:
        p = np.where(t >= success_at, 1.0, p)
    return p.astype(np.float32)


def _batch(kinds):
    """Rollouts of kind "success" (success event at 32), "fail" (contact lost at F_FAIL after
    rising like the success), "term" (success event at 32, then knocked over: final failure)."""
    E = len(kinds)
    obs = np.zeros((E, T, 2), np.float32)
    events = np.zeros((E, T, 1), bool)
    outcome, cf, prog = [], [], []
    contact = np.zeros((E, T), bool)
    for e, k in enumerate(kinds):
        if k == "success":
            p = _progress(success_at=32); outcome.append(C.SUCCESS); cf.append(32)
            contact[e, ONSET:32] = True
        elif k == "fail":
            p = _progress(fall_at=F_FAIL - 2); outcome.append(C.FAILED); cf.append(-1)
            contact[e, ONSET:F_FAIL - 3] = True          # support weakens, then contact is lost
            events[e, F_FAIL:, 0] = True
        elif k == "term":
            p = _progress(success_at=32); outcome.append(C.FAILED); cf.append(32)
            contact[e, ONSET:36] = True
            events[e, 36:, 0] = True                      # knocked over after completion
        prog.append(p)
        obs[e, :, 0] = p
        obs[e, :, 1] = contact[e]
    return C.Rollouts(obs=jnp.asarray(obs), valid=jnp.ones((E, T), bool), events=jnp.asarray(events),
                      outcome=jnp.asarray(outcome, jnp.int32), complete_frame=jnp.asarray(cf, jnp.int32),
                      progress=jnp.asarray(np.stack(prog)), contact=jnp.asarray(contact))


def _np(lab):
    return {k: np.asarray(getattr(lab, k)) for k in ("a", "a_mask", "z", "z_mask", "frontier")}


# ------------------------------------------------------------------------------------------ admittance
def test_same_contact_phase_same_admittance_label_in_failing_and_succeeding_rollouts():
    b = _batch(["fail", "success"])
    lab = _np(C.label_rollouts(b, CFG))
    prog = np.asarray(b.progress)
    # Independent truth: the failure interval [F_FAIL - lead, F_FAIL) of the failing rollout (all
    # engaged) spans this progress range; the phase is every engaged frame inside it.
    lo, hi = prog[0, F_FAIL - CFG.lead:F_FAIL].min(), prog[0, F_FAIL - CFG.lead:F_FAIL].max()
    np.testing.assert_allclose(np.asarray(lab_phase := C.label_rollouts(b, CFG).phase), [lo, hi], rtol=1e-6)
    del lab_phase
    t = np.arange(T)
    truth = (t[None] >= ONSET) & (prog >= lo) & (prog <= hi)
    both = lab["a_mask"][0] & lab["a_mask"][1]
    # The two rollouts have the same progress before the failing one falls back: same labels there.
    same = both & (t < F_FAIL - 2)
    assert same.sum() >= 15
    np.testing.assert_array_equal(lab["a"][0][same], lab["a"][1][same])
    # The succeeding rollout is labelled positive over the phase (the reverted code: all 0).
    m1 = lab["a_mask"][1]
    np.testing.assert_array_equal(lab["a"][1][m1], truth[1][m1])
    assert lab["a"][1][m1].sum() >= 10
    # Before contact: negative in both, although the phase starts at progress 0.
    assert lo == 0.0 and not lab["a"][:, :ONSET].any() and lab["a_mask"][:, :ONSET - 1].all()
    # The failing rollout's whole failure interval is positive; its post-failure suffix is discarded.
    assert lab["a"][0, F_FAIL - CFG.lead + 1:F_FAIL].all()
    assert not lab["a_mask"][0, F_FAIL:].any() and lab["frontier"][0] == F_FAIL
    # Past the phase (progress above hi) the succeeding rollout needs no correction.
    assert not lab["a"][1][prog[1] > hi + 0.05].any()


def test_phase_labels_drop_ambiguous_transition_frames():
    b = _batch(["fail", "success"])
    lab = _np(C.label_rollouts(b, CFG))
    for e in range(2):
        a, m = lab["a"][e], lab["a_mask"][e]
        # The phase starts at contact (frame ONSET): margin 1 excludes [ONSET - 1, ONSET + 1).
        assert not m[ONSET - 1] and not m[ONSET] and m[ONSET + 1] and a[ONSET + 1] and m[ONSET - 2] and not a[ONSET - 2]
    # A succeeding-only batch (no failure): no phase, no positive, nothing excluded before the end.
    lab0 = _np(C.label_rollouts(_batch(["success"]), CFG))
    assert not lab0["a"].any() and lab0["a_mask"].all()


def test_termination_failure_adds_no_failure_interval_and_discards_post_success():
    # A rollout that completed but was not terminated fails *after* the success event: that is no
    # admittance failure (its interval would otherwise stretch the phase up to progress 1).
    b = _batch(["fail", "success", "term"])
    lab = C.label_rollouts(b, CFG)
    ref = C.label_rollouts(_batch(["fail", "success"]), CFG)
    np.testing.assert_allclose(np.asarray(lab.phase), np.asarray(ref.phase))
    l = _np(lab)
    assert l["frontier"][2] == 32 and not l["a_mask"][2, 32:].any() and not l["z_mask"][2, 32:].any()
    # Before its success event it is labelled like the success.
    m = l["a_mask"][1] & l["a_mask"][2]
    np.testing.assert_array_equal(l["a"][1][m], l["a"][2][m])
    # Completion: never negative at the success event (frames [32 - z_margin, ...) excluded).
    assert not (l["z_mask"][2] & (np.arange(T) >= 32 - CFG.z_margin)).any()


def _linear_classifier(weight, bias):
    """A frozen 'predecessor': logit = weight * obs[..., 0] + bias on the newest frame (hidden=())."""
    F = 2 * 2
    kernel = np.zeros((F, 1), np.float32)
    kernel[2, 0] = weight          # (h_o=2, D=2) flattened: newest frame's feature 0
    params = {"Dense_0": {"kernel": jnp.asarray(kernel), "bias": jnp.asarray([bias], jnp.float32)}}
    return C.TimingClassifier(params=params, mean=jnp.zeros(F), std=jnp.ones(F), hidden=())


def test_predecessor_propagates_outside_the_phase_events_decide_inside():
    b = _batch(["fail", "success"])
    prog = np.asarray(b.progress)
    base = _np(C.label_rollouts(b, CFG))
    # Predecessor that says "admittance" for every frame with progress > 0.9 (outside the phase)
    # and, wrongly, "no admittance" everywhere below it (inside the phase).
    pred = _linear_classifier(200.0, -180.0)
    lab = _np(C.label_rollouts(b, CFG, pred, C.label_rollouts(b, CFG).phase))
    inside = base["a"] & base["a_mask"]
    np.testing.assert_array_equal((lab["a"] & lab["a_mask"])[inside], True)    # events win inside
    t = np.arange(T)
    hi_prog = (prog > 0.9) & lab["a_mask"] & (t < 32)
    assert hi_prog[1].sum() >= 2 and lab["a"][hi_prog].all()                   # propagated outside
    # From the success event (frame 32) on the task is complete: A = 0 whatever the predecessor says.
    assert lab["a_mask"][1, 33:].all() and not lab["a"][1, 32:].any()
    # Uncertain predictions (|p - 0.5| < band) outside the phase are omitted.
    unsure = _linear_classifier(0.0, 0.1)
    lu = _np(C.label_rollouts(b, CFG, unsure, C.label_rollouts(b, CFG).phase))
    decided = base["a"] | (np.arange(T)[None] >= np.asarray([-1, 32])[:, None]) & (np.asarray([-1, 32])[:, None] >= 0)
    np.testing.assert_array_equal(lu["a_mask"], base["a_mask"] & decided)
    assert lu["a_mask"][0].sum() == base["a"][0].sum() and not lu["a"][1, 32:].any()


def test_run_curriculum_pools_the_phase_over_stages_and_relabels_and_passes_z():
    init = _batch(["fail", "success", "success"])
    seen = []

    def rollout_fn(k, a_model, z_model):
        seen.append((k, type(a_model).__name__, type(z_model).__name__))
        # Stage 1: a Nice Try that fails later (contact lost at 34 after rising to progress 1.0).
        b = _batch(["success", "fail", "success"])
        ev = np.asarray(b.events).copy(); ev[1] = False; ev[1, 34:, 0] = True
        p = np.asarray(b.progress).copy(); p[1] = _progress()
        c = np.asarray(b.contact).copy(); c[1, ONSET:33] = True
        return b.replace(events=jnp.asarray(ev), progress=jnp.asarray(p), contact=jnp.asarray(c),
                         outcome=b.outcome.at[1].set(C.NICE_TRY))

    fit = C.FitConfig(hidden=(8,), steps=20, batch_size=32)
    res = C.run_curriculum(jax.random.PRNGKey(0), init, rollout_fn, 2, CFG, fit, with_z=True)
    assert seen == [(1, "TimingClassifier", "TimingClassifier")] and len(res.z_models) == 1
    ph0 = np.asarray(C.label_rollouts(init, CFG).phase)
    ph = np.asarray(res.phase)
    assert ph[0] == ph0[0] and ph[1] > ph0[1] + 0.1        # the later failure extends the phase
    # Stage 0 was relabelled with the pooled phase: its succeeding rollout now has more positives.
    before = np.asarray(C.label_rollouts(init, CFG).a)[1].sum()
    assert np.asarray(res.labels[0].a & res.labels[0].a_mask)[1].sum() > before
    for lab in res.labels:
        np.testing.assert_allclose(np.asarray(lab.phase), ph)


# ------------------------------------------------------------------------------------------ completion
def test_completion_labels_from_the_success_event_window():
    b = _batch(["success", "fail"])
    cfg = CFG.replace(z_window=5)
    lab = _np(C.label_rollouts(b, cfg))
    np.testing.assert_array_equal(np.nonzero(lab["z"][0] & lab["z_mask"][0])[0], np.arange(32, 37))
    assert not lab["z_mask"][0, 37:].any() and not lab["z_mask"][0, 32 - cfg.z_margin:32].any()
    assert lab["z_mask"][0, :32 - cfg.z_margin].all() and not lab["z"][0, :32].any()
    assert not lab["z"][1].any() and lab["z_mask"][1, :F_FAIL].all()
    # window 0: every frame after the event.
    lab_all = _np(C.label_rollouts(b, CFG))
    assert (lab_all["z"][0] & lab_all["z_mask"][0]).sum() == T - 32
    # Old-style rollouts (no progress) keep the original completion rule; the window caps it.
    old = b.replace(progress=None, contact=None)
    lo = _np(C.label_rollouts(old, cfg))
    np.testing.assert_array_equal(np.nonzero(lo["z"][0] & lo["z_mask"][0])[0], np.arange(32, 37))


# ------------------------------------------------------------------------------------------ pipeline
def _episodes(progress_log, force_log, success, events_log=None, stride=5):
    """Minimal :class:`Episodes` (log rate) for the pipeline's rollout conversion."""
    E, Tl = progress_log.shape
    z = lambda *s: np.zeros((E, Tl) + s, np.float32)
    wrench = z(6); wrench[..., 0] = force_log
    obs = np.stack([progress_log, force_log], -1).astype(np.float32)
    ev = np.zeros((E, Tl, 4), bool) if events_log is None else events_log
    return Episodes(tcp_pos=z(3), tcp_quat=z(4), tcp_vel=z(6), ref_pos=z(3), ref_quat=z(4), ref_K=z(3, 3),
                    wrench=wrench, obs=obs, events=ev, progress=progress_log.astype(np.float32),
                    success=np.asarray(success, bool), failed=np.zeros(E, bool), reason=np.zeros(E, np.int32),
                    gate=z(), rho=z(), A=z(), Z=z(), log_dt=0.02, stride=stride)


def _log(p_policy, stride=5):
    return np.repeat(np.asarray(p_policy, np.float32), stride, axis=-1)


def _ctx(**timing):
    cfg = GIPDConfig()
    import dataclasses
    cfg = dataclasses.replace(cfg, timing=dataclasses.replace(cfg.timing, **timing))
    return SimpleNamespace(cfg=cfg, task=SimpleNamespace(policy_dt=0.1))


def test_nice_try_is_a_failure_past_the_replay_failure_frontier():
    ctx = _ctx()
    t = np.arange(T)
    rise = lambda top: np.clip((t - 12) / 14, 0, 1) * top
    # Replays: two fail (reach 0.6 and 0.7 before losing contact), one succeeds.
    ev = np.zeros((3, T * 5, 4), bool); ev[0, 30 * 5:, 0] = True; ev[1, 30 * 5:, 0] = True
    prog = np.stack([np.where(t < 30, rise(0.6), 0.0), np.where(t < 30, rise(0.7), 0.0), np.where(t >= 30, 1.0, rise(0.95))])
    force = np.stack([(t >= 10) & (t < 29), (t >= 10) & (t < 29), (t >= 10) & (t < 30)]) * 3.0
    replay = _episodes(_log(prog), _log(force), [False, False, True], ev)
    ref = P._nice_try_reference(replay, ctx)
    assert ref == pytest.approx(0.65, abs=1e-6)
    # Curriculum rollouts: fails at 0.5 (Failed), fails at 0.9 (Nice Try), reaches its success event
    # and is knocked over (Nice Try), succeeds (Successful).
    ev2 = np.zeros((4, T * 5, 4), bool); ev2[0, 30 * 5:, 0] = True; ev2[1, 32 * 5:, 0] = True
    prog2 = np.stack([np.where(t < 30, rise(0.5), 0.0), np.where(t < 32, rise(0.9), 0.0),
                      np.where(t >= 28, 1.0, rise(0.95)), np.where(t >= 28, 1.0, rise(0.95))])
    force2 = np.stack([(t >= 10) & (t < 29)] * 4) * 3.0
    r = P._as_rollouts(_episodes(_log(prog2), _log(force2), [False, False, False, True], ev2), ref, ctx)
    assert np.asarray(r.outcome).tolist() == [C.FAILED, C.NICE_TRY, C.NICE_TRY, C.SUCCESS]
    # Success events recorded (latched progress 1) for the last two; contact from the wrench.
    assert np.asarray(r.complete_frame).tolist() == [-1, -1, 28, 28]
    np.testing.assert_array_equal(np.asarray(r.contact)[0], (t >= 10) & (t < 29))
    # The knocked-over rollout gets no after-peak stall flag (a termination failure).
    assert not np.asarray(r.events)[2].any()
    # The old rule (progress beyond the replay's own + 0.05) called the 0.9 failure Failed whenever
    # its own replay had reached 0.95 (replay 2): the pooled frontier makes it a Nice Try.


def test_stage_curriculum_labels_and_gates_with_frozen_models(tmp_path, monkeypatch):
    """stage_curriculum end to end on scripted rollouts: later rollouts receive the frozen A and Z
    models, the summary reports Nice Try and the label counts, successes get admittance positives."""
    ctx = _ctx(steps=20, stages=3)
    ctx.path = lambda name: str(tmp_path / name)
    ctx.key_for = lambda name: jax.random.PRNGKey(len(name))
    ctx.cfg = __import__("dataclasses").replace(ctx.cfg, policy=__import__("dataclasses").replace(ctx.cfg.policy, obs_history=2))
    t = np.arange(T)
    rise = np.clip((t - 12) / 14, 0, 1)
    calls = []

    def fake_replay(ctx_, a_model, label, z_model=None):
        calls.append((label, a_model is not None, z_model is not None))
        k = 0 if label == "replay" else int(label.split("-")[1])
        E = 4
        prog = np.tile(np.where(t >= 28, 1.0, rise), (E, 1))
        ev = np.zeros((E, T * 5, 4), bool)
        success = np.ones(E, bool)
        fail_top = [0.6, 0.9][min(k, 1)]
        for e in range(2 - min(k, 1)):                  # 2 failures in the replay, 1 later
            prog[e] = np.where(t < 30, np.minimum(rise, fail_top), 0.0)
            ev[e, 30 * 5:, 0] = True
            success[e] = False
        force = np.tile(((t >= 10) & (t < 29)) * 3.0, (E, 1))
        return _episodes(_log(prog), _log(force), success, ev)

    monkeypatch.setattr(P, "_replay_rollout", fake_replay)
    summary = P.stage_curriculum(ctx)
    assert calls == [("replay", False, False), ("curriculum-1", True, True), ("curriculum-2", True, True)]
    assert summary["stage_0"]["failed"] == 2 and summary["stage_1"]["nice_try"] == 1
    for k in range(3):
        lab = summary[f"stage_{k}"]["labels"]
        assert lab["a_pos_successful"] > 0 and lab["z_pos"] > 0
    z = np.load(tmp_path / "curriculum_labels.npz")
    assert {"a_0", "a_2", "z_mask_1", "hist_2"} <= set(z.files)


# ------------------------------------------------------------------------------------------ directions
def _contact_demo(T=150, onset=60, wobble=0.03):
    """Approach along +x (the last 15 frames with a lateral wobble in y), then the finger presses
    into a face whose inward normal is +x while sliding up it (+z): n = +x after the settling."""
    v = np.zeros((T, 3)); f = np.zeros((T, 3))
    v[:onset, 0] = 0.04
    v[onset - 15:onset + 3, 1] = wobble
    v[onset:, 2] = 0.03
    f[onset:, 0] = -5.0                                  # reaction out of the face
    f[onset:, 2] = -1.0                                  # friction against the upward slide
    return jnp.asarray(v), jnp.asarray(f)


def test_pre_contact_frames_take_the_settled_contact_direction():
    params = L.make_label_params(half_width=10, sigma=4.0, v_min=2e-3, f_min=1.0)
    v, f = _contact_demo()
    lab = L.interaction_labels(v, f, params, "contact")
    nu, n = np.asarray(lab.nu) > 0, np.asarray(lab.n)
    i0 = int(np.argmax(nu))
    ex = np.array([1.0, 0, 0])
    # The first valid frame's eq. 5 direction is a window transient (what the reverted code copied).
    assert np.degrees(np.arccos(n[i0] @ ex)) > 10
    # Pre-contact frames: the settled direction, deterministic and with no lateral component.
    assert i0 > 20
    np.testing.assert_allclose(n[:i0], np.broadcast_to(n[0], n[:i0].shape), atol=1e-7)
    assert np.degrees(np.arccos(np.clip(n[0] @ ex, -1, 1))) < 3 and abs(n[0, 1]) < 0.03
    # Independent truth: the gamma-weighted mean of eq. 5's n over [i0 + h, i0 + h + n_stable).
    w = np.asarray(lab.gamma)[i0 + 10:i0 + 15]
    d = (w[:, None] * n[i0 + 10:i0 + 15]).sum(0)
    np.testing.assert_allclose(n[0], d / np.linalg.norm(d), atol=1e-6)
    # Valid frames keep eq. 5; an explicit (task) direction replaces only the pre-contact frames.
    given = np.array([0.0, 0.6, 0.8])
    lab2 = L.interaction_labels(v, f, params, "contact", pre_contact=given)
    n2 = np.asarray(lab2.n)
    np.testing.assert_allclose(n2[nu], n[nu], atol=1e-7)
    np.testing.assert_allclose(n2[:i0], np.broadcast_to(given, n2[:i0].shape), atol=1e-7)
    # Invalid frames after the first contact keep the nearest earlier valid direction.
    last = int(np.nonzero(nu)[0][-1])
    if last < len(nu) - 1:
        np.testing.assert_allclose(n[last + 1:], np.broadcast_to(n[last], n[last + 1:].shape))


def test_nominal_direction_pools_demonstrations():
    params = L.make_label_params(half_width=10, sigma=4.0)
    vs, fs = zip(*[_contact_demo(wobble=w) for w in (0.03, -0.03, 0.02)])
    v, f = jnp.stack(vs), jnp.stack(fs)
    lab = L.interaction_labels(v, f, params, "contact")
    d = L.pre_contact_direction(lab.n, lab.nu > 0, lab.gamma, params)
    n0 = np.asarray(L.nominal_direction(d))
    assert abs(np.linalg.norm(n0) - 1) < 1e-6 and n0[0] > 0.999
    # Pipeline helper: "task" pools, "demo" leaves it to the labeller.
    np.testing.assert_allclose(np.asarray(P._pre_contact_direction(lab, params, "task")), n0, atol=1e-6)
    assert P._pre_contact_direction(lab, params, "demo") is None
