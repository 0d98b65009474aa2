import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cmpjax.control import admittance as adm

DT = 1e-3
TT = 1500  # one sequence length for every scan test: a single compilation is reused (jit cache)
_RUN = jax.jit(adm.run)


def _seq(T=TT, *, n=(0.0, 0.0, 1.0), A=1.0, Z=0.0, force=(0.0, 0.0, 0.0), p0=None, age=0.0,
         valid=True, eligible=True):
    """Constant-nominal input sequence of length T (arrays may be given per tick)."""
    p0 = np.zeros((T, 3)) if p0 is None else p0
    wrench = np.concatenate([np.broadcast_to(np.asarray(force, float), (T, 3)), np.zeros((T, 3))], -1)
    K = np.diag([800.0, 800.0, 300.0])
    return adm.make_inputs(p0=p0, q0=np.array([1.0, 0, 0, 0]), K0=K, n_hat=np.broadcast_to(n, (T, 3)),
                           A=A, Z=Z, wrench=wrench, dt=DT, eligible=eligible, wrench_age=age,
                           wrench_valid=valid)


def _run(params, inputs):
    return _RUN(params, adm.init(params), inputs)


def _contact_run(params, T, gap, k_env):
    """Closed loop (one lax.scan) against a spring surface at ``gap`` along n = +z: reaction -k pen n."""
    n = jnp.array([0.0, 0.0, 1.0])
    x0 = adm.make_inputs(jnp.zeros(3), jnp.array([1.0, 0, 0, 0]), jnp.eye(3) * 500.0, n, 1.0, 0.0,
                         jnp.zeros(6), DT)

    def body(carry, _):
        state, force = carry
        state, o = adm.step(params, state, x0.replace(wrench=jnp.concatenate([force, jnp.zeros(3)])))
        pen = jnp.maximum(0.0, jnp.dot(o.p_d, n) - gap)
        return (state, -k_env * pen * n), o

    _, o = jax.jit(lambda: jax.lax.scan(body, (adm.init(params), jnp.zeros(3)), None, length=T))()
    return jax.tree_util.tree_map(np.asarray, o)


def test_correction_exactly_along_n(x64):
    rng = np.random.default_rng(0)
    T = TT
    # Slowly rotating direction (within max_dir_change), random forces, moving nominal.
    ang = np.linspace(0, 1.5, T)
    n = np.stack([np.sin(ang), np.zeros(T), np.cos(ang)], -1) * rng.uniform(0.8, 1.5, (T, 1))
    p0 = np.cumsum(rng.normal(0, 1e-4, (T, 3)), 0)
    params = adm.make_params("progress", v_max=0.05, a_max=5.0)
    x = _seq(T, n=n, p0=p0, force=rng.normal(0, 5, (T, 3)) - 10 * n)
    _, o = _run(params, x)
    c = np.asarray(o.p_d) - p0
    nn = np.asarray(o.n)
    np.testing.assert_allclose(np.linalg.norm(nn, axis=-1), 1.0, atol=1e-12)
    ortho = c - np.sum(c * nn, -1, keepdims=True) * nn
    assert np.max(np.abs(ortho)) < 1e-15 + 1e-12 * np.max(np.abs(p0))
    np.testing.assert_allclose(np.sum(c * nn, -1), o.rho, atol=1e-12)
    assert np.max(np.abs(o.rho)) > 1e-3  # the test exercised a real correction
    np.testing.assert_allclose(nn, n / np.linalg.norm(n, axis=-1, keepdims=True), atol=1e-12)


@pytest.mark.parametrize("mode", ["search", "progress"])
def test_rho_and_acceleration_bounded(mode):
    rng = np.random.default_rng(1)
    T = TT
    params = adm.make_params(mode, rho_max=0.005, a_max=0.3, v_max=0.05, v_search=0.05, v_ret=0.05,
                             n_on=3, n_off=3)
    A = (rng.random(T) < 0.7).astype(float)
    A = np.repeat(A[::50], 50)[:T]
    f = np.zeros((T, 3)); f[:, 2] = -np.repeat(rng.uniform(0, 50, T // 100 + 1), 100)[:T]
    _, o = _run(params, _seq(T, A=A, force=f))
    rho, v = np.asarray(o.rho), np.asarray(o.v)
    assert np.max(np.abs(rho)) <= 0.005 + 1e-7
    assert np.max(np.abs(rho)) > 0.0049  # limits were reached
    dv = np.diff(np.concatenate([[0.0], v]))
    assert np.max(np.abs(dv)) <= 0.3 * DT * (1 + 1e-5)
    # Realised motion of the command: second difference of rho also within a_max (braking envelope).
    acc = np.diff(np.concatenate([[0.0, 0.0], rho]), 2) / DT ** 2
    assert np.max(np.abs(acc)) <= 0.3 * 1.05
    assert np.all(np.isfinite(np.asarray(o.p_d)))


@pytest.mark.parametrize("mode", ["search", "progress"])
def test_retreat_when_overloaded(mode):
    params = adm.make_params(mode, f_over=20.0, v_ret=0.01, a_max=2.0)
    T = TT
    f = np.zeros((T, 3)); f[:150, 2] = -5.0; f[150:, 2] = -25.0   # f_c = 5 then 25 N
    _, o = _run(params, _seq(T, force=f))
    np.testing.assert_allclose(o.f_c[150:], 25.0)
    assert np.all(o.retreat[150:]) and not np.any(o.retreat[:150])
    np.testing.assert_allclose(o.v_star[160:], -0.01, atol=1e-7)
    assert o.v[-1] == pytest.approx(-0.01, abs=1e-6)
    assert np.all(np.diff(o.rho[170:]) < 0)


def test_search_moves_inward_only_while_contact_lost():
    params = adm.make_params("search", v_search=0.01, f_loss=3.0, f_over=30.0, a_max=5.0,
                             rho_max=0.05)
    f_c = np.linspace(0, 40, 81)
    v = np.asarray(jax.vmap(adm.mode_velocity, (None, 0))(params, f_c))
    ref = np.where(f_c >= 30.0, -params.v_ret, np.where(f_c < 3.0, 0.01, 0.0))
    np.testing.assert_allclose(v, ref, atol=1e-7)
    # Closed loop against a spring surface 1 cm away along n: move in until contact, then stop.
    o = _contact_run(params, 1500, gap=0.01, k_env=2000.0)
    inward = np.diff(o.rho) > 1e-9
    assert np.all(o.f_c[:-1][o.v_star[1:] > 0] < 3.0)
    assert inward[:200].any() and not inward[-300:].any()
    assert 3.0 <= o.f_c[-1] < 30.0
    # No contact at all (reaction absent): search keeps moving inward until rho_max.
    _, o2 = _run(params, _seq(1500))
    assert float(o2.rho[-1]) > 0.0145 and np.all(np.diff(o2.rho) >= 0)


def test_progress_speed_rises_with_resistance():
    params = adm.make_params("progress", v_min=0.002, v_max=0.02, f_s=5.0, f_over=30.0)
    f_c = np.linspace(0, 29.9, 300)
    v = np.asarray(jax.vmap(adm.mode_velocity, (None, 0))(params, f_c))
    np.testing.assert_allclose(v, 0.002 + 0.018 * f_c / (5.0 + f_c), rtol=1e-5)
    assert np.all(np.diff(v) > 0)
    # Through step(): steady velocity under constant resistance increases with the force.
    finals = []
    for F in [0.0, 2.0, 5.0, 10.0, 20.0]:
        _, o = _run(adm.make_params("progress", v_min=0.002, v_max=0.02, a_max=5.0, rho_max=1.0),
                    _seq(force=(0, 0, -F)))
        finals.append(float(o.v[-1]))
    assert np.all(np.diff(finals) > 0)
    np.testing.assert_allclose(finals[2], 0.002 + 0.018 * 0.5, rtol=1e-4)


def test_release_is_smooth_when_gate_drops():
    params = adm.make_params("search", a_max=0.5, tau_release=0.05, n_off=10, rho_max=0.02, v_search=0.01)
    T = TT
    A = np.ones(T); A[500:] = 0.0
    _, o = _run(params, _seq(T, A=A))
    rho, v, g = np.asarray(o.rho), np.asarray(o.v), np.asarray(o.gate)
    assert np.all(g[:4] == 0) and np.all(g[4:509] == 1) and np.all(g[509:] == 0)  # n_on / n_off dwell
    # The gate drops at tick 509 while rho still moves inward: it decelerates within a_max, then
    # releases monotonically without crossing zero.
    k = int(np.argmax(rho))
    peak = rho[k]
    assert peak > 0.004 and 509 <= k <= 509 + int(0.01 / (0.5 * DT)) + 1
    assert peak - rho[509] <= 0.01 ** 2 / (2 * 0.5) + 0.01 * DT
    after = rho[k:]
    assert np.all(np.diff(after) <= 1e-12)          # monotone release
    assert np.min(after) >= -1e-9                   # no overshoot through zero
    assert after[-1] < 1e-3 * peak                  # released
    assert np.max(np.abs(np.diff(v))) <= 0.5 * DT * (1 + 1e-5)


def test_bad_or_stale_wrench_turns_gate_off_without_nan():
    params = adm.make_params("progress", max_age=0.01)
    T = TT
    x = _seq(T, force=(0, 0, -5.0))
    w = np.array(x.wrench); w[10:15, 2] = np.nan; w[20:22, 4] = np.inf
    age = np.zeros(T); age[30:35] = 0.5
    valid = np.ones(T, bool); valid[40:43] = False
    x = x.replace(wrench=jnp.asarray(w), wrench_age=jnp.asarray(age), wrench_valid=jnp.asarray(valid))
    _, o = _run(params, x)
    bad = np.zeros(T, bool); bad[10:15] = bad[20:22] = bad[30:35] = bad[40:43] = True
    assert np.all(np.asarray(o.gate)[bad] == 0) and np.all(~np.asarray(o.fresh)[bad])
    assert np.all(np.asarray(o.gate)[5:10] == 1)
    for leaf in jax.tree_util.tree_leaves(o):
        assert np.all(np.isfinite(np.asarray(leaf, float)))
    # NaN in the nominal command: last command is held, no NaN.
    p0 = np.zeros((T, 3)); p0[25] = np.nan
    _, o2 = _run(params, _seq(T, p0=p0))
    assert bool(o2.holding[25]) and np.all(np.isfinite(np.asarray(o2.p_d)))
    np.testing.assert_array_equal(o2.p_d[25], o2.p_d[24])


def test_lateral_force_and_torque_limits():
    params = adm.make_params("progress", f_lat_max=10.0, tau_max=2.0)
    f = np.tile([0, 0, -5.0], (TT, 1)); f[1, 0] = 11.0
    x = _seq(force=f)
    w = np.array(x.wrench); w[2, 3] = 3.0
    _, o = _run(params, x.replace(wrench=jnp.asarray(w)))
    np.testing.assert_array_equal(np.asarray(o.safe)[:4], [True, False, False, True])


def test_latched_completion_holds():
    params = adm.make_params("progress", z_on=0.8, z_dwell=5, a_max=5.0)
    T = TT
    Z = np.zeros(T); Z[50:54] = 0.9; Z[80:85] = 0.95; Z[85:] = 0.0   # 4 ticks: too short; 5: latch
    p0 = np.stack([np.linspace(0, 0.1, T), np.zeros(T), np.zeros(T)], -1)
    _, o = _run(params, _seq(T, Z=Z, p0=p0, force=(0, 0, -5.0)))
    zb = np.asarray(o.z_bar)
    assert not zb[:84].any() and zb[84:].all()
    held = np.asarray(o.p_d)[83]
    np.testing.assert_array_equal(np.asarray(o.p_d)[84:], np.broadcast_to(held, (T - 84, 3)))
    assert np.all(np.asarray(o.gate)[84:] == 0) and np.all(np.asarray(o.holding)[84:])
    np.testing.assert_array_equal(np.asarray(o.K_d)[-1], np.asarray(o.K_d)[83])
    assert np.all(np.asarray(o.v)[84:] == 0)


def test_admittance_hysteresis():
    params = adm.make_params("search", a_on=0.6, a_off=0.4, n_on=4, n_off=3)
    A = np.array([0.7, 0.7, 0.7, 0.5, 0.7, 0.7, 0.7, 0.7, 0.5, 0.3, 0.3, 0.7, 0.3, 0.3, 0.3, 0.5])
    A = np.concatenate([A, np.random.default_rng(0).random(TT - len(A))])
    _, o = _run(params, _seq(A=A))
    # Plain-Python reference of the hysteresis rule in papers/README.md.
    on, ca, cb, ref = False, 0, 0, []
    for a in A:
        ca = ca + 1 if a > 0.6 else 0
        cb = cb + 1 if a < 0.4 else 0
        on = (cb < 3) if on else (ca >= 4)
        ref.append(on)
    np.testing.assert_array_equal(np.asarray(o.a_bar), ref)
    assert any(ref) and not all(ref)


def test_direction_validation():
    params = adm.make_params("search", max_dir_change=0.05, rho_reanchor=1e-4, tau_release=0.02)
    T = TT
    n = np.tile([0.0, 0.0, 1.0], (T, 1))
    n[200] = [0.0, 1.0, 0.0]        # abrupt change while rho is large: rejected
    n[210] = [np.nan, 0.0, 1.0]     # NaN direction: rejected
    n[220] = [0.0, 0.0, 0.1]        # too short: rejected
    _, o = _run(params, _seq(T, n=n))
    dv = np.asarray(o.dir_valid)
    assert not dv[200] and not dv[210] and not dv[220] and dv[199] and dv[201]
    np.testing.assert_allclose(np.asarray(o.n)[[200, 210, 220]], np.tile([0, 0, 1.0], (3, 1)))
    assert np.all(np.isfinite(np.asarray(o.p_d)))
    # A sustained flip is accepted only after the correction has been released (no command jump).
    n2 = np.tile([0.0, 0.0, 1.0], (T, 1)); n2[200:] = [0.0, 0.0, -1.0]
    _, o2 = _run(params, _seq(T, n=n2))
    dv2 = np.asarray(o2.dir_valid)
    first = 200 + int(np.argmax(dv2[200:]))
    assert dv2[200:].any() and first > 200 and abs(float(o2.rho[first - 1])) <= 1e-4
    # The residual correction is projected on the new axis: no jump, the command's acceleration
    # stays within a_max through the flip and the re-anchoring.
    acc = np.linalg.norm(np.diff(np.asarray(o2.p_d, float), 2, axis=0), axis=-1) / DT ** 2
    assert np.max(acc) <= float(params.a_max) * 1.05


def test_vmap_over_params_and_modes_no_retrace():
    x = _seq(force=(0, 0, -12.0))
    ps = [adm.make_params("progress", f_over=10.0, v_max=0.02), adm.make_params("progress", f_over=20.0, v_max=0.02),
          adm.make_params("search", v_max=0.02)]
    batched = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *ps)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def sweep(p):
        return jax.vmap(lambda q: adm.run(q, adm.init(q), x))(p)

    _, o = sweep(batched)
    _, o = sweep(batched)
    r = np.asarray(o.retreat)
    assert np.all(r[0]) and not np.any(r[1]) and not np.any(r[2])
    # f_c = 12 N: progress speed from eq. 22; search holds still (f_loss <= f_c < f_over).
    np.testing.assert_allclose(o.v_star[1, -1], 0.02 * 12 / 17, rtol=1e-5)
    assert float(o.v_star[2, -1]) == 0.0


def test_bad_configuration_raises():
    with pytest.raises(ValueError, match="mode"):
        adm.make_params("push")
    with pytest.raises(ValueError, match="a_off"):
        adm.make_params(a_on=0.3, a_off=0.5)
    with pytest.raises(ValueError, match="rho_max"):
        adm.make_params(rho_max=0.0)
    with pytest.raises(ValueError, match="unknown"):
        adm.make_params(v_fast=1.0)
    with pytest.raises(ValueError, match="wrench"):
        adm.make_inputs(np.zeros(3), np.array([1.0, 0, 0, 0]), np.eye(3), np.ones(3), 1.0, 0.0,
                        np.zeros(3), DT)
