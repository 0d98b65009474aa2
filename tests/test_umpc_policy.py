import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cmpjax.control import exploration as ex
from cmpjax.methods.umpc_art import policy as pol
from cmpjax.primitives import cartesian_dmp as cdmp
from cmpjax.primitives import dmp
from cmpjax.primitives import wrench_dmp

DT = 0.02
S = pol.Stage


@pytest.fixture(scope="module")
def params():
    cfg = cdmp.CartesianDMPConfig(dmp.DMPConfig(n_basis=8))
    T = 101
    s = np.linspace(0, 1, T)[:, None]
    p = np.array([0.4, 0.0, 0.2]) + s * np.array([0.0, 0.0, -0.1])
    q = np.tile([1.0, 0.0, 0.0, 0.0], (T, 1))
    w = np.concatenate([np.zeros((T, 2)), -5.0 * s, np.zeros((T, 3))], axis=1)
    align, insert = wrench_dmp.fit_stages(cfg, jnp.asarray(p), jnp.asarray(q), jnp.asarray(w), 0.01, [50])
    return pol.Params(dmp_config=cfg, align=align, insert=insert, p_goal=jnp.array([0.4, 0.0, 0.1]),
                      n_d=jnp.array([0.0, 0.0, -1.0]), dt=DT, explore_duration=0.2, detect_duration=0.31,
                      n_confirm=3, retreat_duration=0.1, explore_press=2.0)


def _run(params, script, n_ticks=400):
    """Closed loop with an ideal tracker (EE = reference) and a scripted classifier."""
    step = jax.jit(lambda st, lab, p, q: pol.step(params, st, pol.Inputs(lab, p, q)))
    st = pol.init(params, jnp.array([0.4, 0.0, 0.2]), jnp.array([1.0, 0, 0, 0]))
    p, q = st.p_hold, st.q_hold
    stages, outs = [], []
    for _ in range(n_ticks):
        lab = script(int(st.stage), int(st.attempt))
        st, out = step(st, lab, p, q)
        p, q = out.p_ref, out.q_ref
        stages.append(int(out.stage))
        outs.append(out)
        if int(st.stage) in (S.DONE, S.ABORT):
            break
    return st, stages, outs


def _sequence(stages):
    seq = [stages[0]]
    for s in stages[1:]:
        if s != seq[-1]:
            seq.append(s)
    return seq


def test_success_path(params):
    st, stages, _ = _run(params, lambda stage, att: 0 if stage == S.DETECT else -1)
    assert _sequence(stages) == [S.ALIGN, S.EXPLORE, S.DETECT, S.INSERT]
    assert int(st.stage) == S.DONE and int(st.attempt) == 0
    # 3 aligned frames confirm: DETECT lasted exactly n_confirm ticks
    assert stages.count(S.DETECT) == 3


def test_retry_then_success(params):
    st, stages, _ = _run(params, lambda stage, att: 0 if (stage == S.DETECT and att == 1) else -1)
    assert _sequence(stages) == [S.ALIGN, S.EXPLORE, S.DETECT, S.RETREAT, S.ALIGN, S.EXPLORE, S.DETECT, S.INSERT]
    assert int(st.stage) == S.DONE and int(st.attempt) == 1


def test_retry_then_abort(params):
    st, stages, _ = _run(params, lambda stage, att: -1)
    assert _sequence(stages) == [S.ALIGN, S.EXPLORE, S.DETECT, S.RETREAT, S.ALIGN, S.EXPLORE, S.DETECT]
    assert int(st.stage) == S.ABORT and int(st.attempt) == 1
    # detection lasted detect_duration each time: ticks at t_stage = 0.02 .. 0.32 >= 0.31
    assert stages.count(S.DETECT) == 2 * 16


def test_spurious_aligned_frames_do_not_confirm(params):
    # aligned label on alternate frames never reaches 3 consecutive -> retry and abort
    counter = {"i": 0}

    def script(stage, att):
        counter["i"] += 1
        return 0 if counter["i"] % 2 else -1

    st, _, _ = _run(params, script)
    assert int(st.stage) == S.ABORT


def test_stage_wrenches_follow_eqs_10_12(params):
    _, stages, outs = _run(params, lambda stage, att: -1)
    stages = np.array(stages)
    i_exp = int(np.flatnonzero(stages == S.EXPLORE)[2])
    i_det = int(np.flatnonzero(stages == S.DETECT)[4])
    last_align = int(np.flatnonzero(stages[:i_exp] == S.ALIGN)[-1])
    hold_w = outs[last_align].wrench  # wDMP wrench held from the end of the alignment stage
    press = 2.0 * np.array([0.0, 0.0, -1.0])  # explore_press along n_d, exploration only
    for i, fn in ((i_exp, lambda t, p: ex.exploration_force(params.explore, t, params.p_goal, p) + press),
                  (i_det, lambda t, p: ex.alignment_force(params.detect, t, params.n_d))):
        first = int(np.flatnonzero(stages == stages[i])[0])
        t_stage = (i - first) * DT
        p_ee = outs[i - 1].p_ref  # the ideal tracker fed the previous reference
        F = np.asarray(fn(t_stage, p_ee))
        # a force at the TCP: no lever-arm torque about the base origin
        np.testing.assert_allclose(outs[i].wrench, hold_w + np.concatenate([F, np.zeros(3)]), atol=1e-4)


def test_scan_and_vmap_match_loop(params):
    _, loop_stages, _ = _run(params, lambda stage, att: -1)
    n = len(loop_stages)

    def rollout(p_goal):
        prm = params.replace(p_goal=p_goal)
        st = pol.init(prm, jnp.array([0.4, 0.0, 0.2]), jnp.array([1.0, 0, 0, 0]))

        def body(c, lab):
            st, p, q = c
            st, out = pol.step(prm, st, pol.Inputs(lab, p, q))
            return (st, out.p_ref, out.q_ref), out.stage

        (st, _, _), stages = jax.lax.scan(body, (st, st.p_hold, st.q_hold), -jnp.ones(n + 5, jnp.int32))
        return st.stage, stages

    goals = jnp.stack([params.p_goal, params.p_goal + 0.01])
    final, stages = jax.jit(jax.vmap(rollout))(goals)
    np.testing.assert_array_equal(final, [S.ABORT, S.ABORT])
    np.testing.assert_array_equal(stages[0, :n], loop_stages)


def test_without_alignment_check_and_with_relative_insertion_goal(params):
    """``check_alignment=False`` (the CIC/MPC/MPVIC baselines): EXPLORE goes to INSERT when it ends,
    without DETECT, whatever the classifier says. ``insert_offset``: the insertion ends at the pose
    where it started plus the offset, not at the learned goal."""
    off = jnp.array([0.0, 0.0, -0.03])
    p = params.replace(check_alignment=False, insert_offset=off)
    st, stages, outs = _run(p, lambda stage, att: -1, n_ticks=2000)
    assert _sequence(stages) == [S.ALIGN, S.EXPLORE, S.INSERT]
    assert int(st.stage) == S.DONE
    start = next(o.p_ref for o, s in zip(outs, stages) if s == S.INSERT)   # first insertion reference
    np.testing.assert_allclose(np.asarray(st.insert_goal), np.asarray(start) + np.asarray(off), atol=2e-3)
    np.testing.assert_allclose(np.asarray(outs[-1].p_ref), np.asarray(st.insert_goal), atol=2e-3)
    assert abs(float(st.insert_goal[2]) - float(params.insert.pose.position.goal[2])) > 0.01


def test_the_check_starts_where_the_exploration_left_the_ee(params):
    """Entering DETECT, the held pose moves across ``n_d`` to the measured EE (the misalignment the
    exploration resolved) and keeps its depth along ``n_d``; the insertion then starts there."""
    step = jax.jit(lambda st, lab, p, q: pol.step(params, st, pol.Inputs(lab, p, q)))
    st = pol.init(params, jnp.array([0.4, 0.0, 0.2]), jnp.array([1.0, 0, 0, 0]))
    p, q = st.p_hold, st.q_hold
    shift = jnp.array([0.002, -0.001, -0.003])      # where the exploration left the EE, off the reference
    held, det_refs = None, []
    for _ in range(300):
        prev = int(st.stage)
        st, out = step(st, jnp.asarray(0 if prev == S.DETECT else -1), p, q)
        if int(out.stage) == S.EXPLORE:
            held = np.asarray(out.p_ref)
            p = out.p_ref + shift
        else:
            p = out.p_ref
        q = out.q_ref
        if int(out.stage) == S.DETECT:
            det_refs.append(np.asarray(out.p_ref))
        if int(st.stage) == S.INSERT:
            break
    assert det_refs, "never reached DETECT"
    want = held + np.array([0.002, -0.001, 0.0])    # across n_d = -z only
    np.testing.assert_allclose(det_refs[0], want, atol=1e-6)
    np.testing.assert_allclose(det_refs[-1], want, atol=1e-6)


def test_abort_holds_the_pose_where_it_stopped(params):
    """Entering ABORT the held pose becomes the measured EE pose (a part the check pushed into its
    mate stays there), not the alignment's end; it holds it from then on."""
    step = jax.jit(lambda st, lab, p, q: pol.step(params, st, pol.Inputs(lab, p, q)))
    st = pol.init(params, jnp.array([0.4, 0.0, 0.2]), jnp.array([1.0, 0, 0, 0]))
    p, q = st.p_hold, st.q_hold
    sunk = jnp.array([0.0005, 0.0, -0.004])          # the check pushed the part 4 mm in
    refs = []
    for _ in range(400):
        st, out = step(st, jnp.asarray(-1), p, q)
        p = out.p_ref + (sunk if int(out.stage) == S.DETECT else 0.0)
        q = out.q_ref
        if int(out.stage) == S.ABORT:
            refs.append(np.asarray(out.p_ref))
        if len(refs) == 5:
            break
    assert len(refs) == 5, "never aborted"
    np.testing.assert_allclose(np.asarray(st.p_hold), refs[0], atol=0)
    np.testing.assert_allclose(refs, np.tile(refs[0], (5, 1)), atol=0)
    assert refs[0][2] < float(params.align.pose.position.goal[2]) - 0.003     # below the alignment's end
