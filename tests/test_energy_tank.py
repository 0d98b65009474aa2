"""Tests for cmpjax.control.energy_tank (Energy tanks eqs. 2-4, 14-17, Algorithm 1)."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cmpjax.control import energy_tank as et


def _run(params, E0, xdot, F_e, sigma2):
    """Scan the tank over (T, ..., M) inputs; returns the stacked outputs."""
    inputs = et.Inputs(xdot=jnp.asarray(xdot), F_e=jnp.asarray(F_e), sigma2=jnp.asarray(sigma2))
    _, out = jax.lax.scan(lambda s, u: et.step(params, s, u), et.init(params, E0), inputs)
    return out


def _numpy_tank(p, E0, xdot, F_e, sigma2, log_map=False):
    """Plain per-DoF Python loop of the README reconstruction of eqs. 2-4, 14-16."""
    E = np.array(E0, float)
    Es, hs, Ks = [], [], []
    Emax, Es_, = np.asarray(p.E_max), np.asarray(p.E_star)
    for t in range(len(xdot)):
        E_next = E.copy()
        for m in range(len(E)):
            h = min(max((E[m] - Es_[m]) / (Emax[m] - Es_[m]), 0.0), 1.0)
            P_in = xdot[t][m] * F_e[t][m]
            s2, lo, hi = sigma2[t][m], float(p.sigma2_min[m]), float(p.sigma2_max[m])
            u = (np.log(s2 / lo) / np.log(hi / lo)) if log_map else (s2 - lo) / (hi - lo)
            P_d = float(p.P_d_min[m]) + (float(p.P_d_max[m]) - float(p.P_d_min[m])) * min(max(u, 0.0), 1.0)
            w = max(1.0 - h, float(p.dissipation_floor))
            E_next[m] = min(max(E[m] + float(p.dt) * (P_in - h * P_in - w * P_d), 0.0), Emax[m])
        E = E_next
        h = np.clip((E - Es_) / (Emax - Es_), 0.0, 1.0)
        Es.append(E.copy()); hs.append(h); Ks.append(np.asarray(p.K_P) * (1 - h) + np.asarray(p.K_min) * h)
    return np.array(Es), np.array(hs), np.array(Ks)


@pytest.mark.parametrize("log_map", [False, True])
def test_matches_numpy_loop(x64, log_map):
    rng = np.random.default_rng(1)
    p = et.make_params(6, dt=0.01, variance_map="log" if log_map else "linear", E_max=0.4, E_star=0.36)
    T = 300
    xdot = rng.normal(0, 0.3, (T, 6)); F_e = rng.normal(2.0, 5.0, (T, 6)); s2 = 10 ** rng.uniform(-3, 0.5, (T, 6))
    E0 = rng.uniform(0, 0.4, 6)
    out = _run(p, E0, xdot, F_e, s2)
    E_ref, h_ref, K_ref = _numpy_tank(p, E0, xdot, F_e, s2, log_map)
    np.testing.assert_allclose(out.E, E_ref, atol=1e-12)
    np.testing.assert_allclose(out.h, h_ref, atol=1e-10)
    np.testing.assert_allclose(out.K, K_ref, atol=1e-8)


def test_energy_stays_in_bounds():
    rng = np.random.default_rng(0)
    p = et.make_params(6, dt=0.05, E_max=[1.0, 0.4, 0.35, 0.6, 1.0, 2.0], E_star=[0.5, 0.36, 0.33, 0.58, 0.1, 0.0])
    T, B = 400, 32
    xdot = rng.normal(0, 2.0, (T, B, 6)); F_e = rng.normal(0, 30.0, (T, B, 6))
    out = _run(p, np.zeros((B, 6)), xdot, F_e, rng.uniform(0, 2, (T, B, 6)))
    E = np.asarray(out.E)
    assert E.min() >= 0.0 and np.all(E <= np.asarray(p.E_max) + 1e-7)
    assert E.max() > 0.3  # the random forcing did fill some tanks (the bounds were exercised)
    h = np.asarray(out.h)
    assert h.min() >= 0.0 and h.max() <= 1.0


def test_no_force_h_decays_and_stiffness_returns():
    p = et.make_params(6, dt=0.01)
    T = 2000
    out = _run(p, np.asarray(p.E_max), np.zeros((T, 6)), np.zeros((T, 6)), np.full((T, 6), 0.5))
    assert np.all(np.asarray(out.h[0]) > 0.9)
    np.testing.assert_array_equal(out.h[-1], 0.0)
    np.testing.assert_allclose(out.K[-1], p.K_P, rtol=1e-6)
    assert np.all(np.diff(np.asarray(out.E), axis=0) <= 1e-7)  # monotone emptying


def test_literal_equations_latch_at_full_tank():
    """dissipation_floor=0 is eq. 3 verbatim: a full tank (h=1) no longer dissipates (documented)."""
    p = et.make_params(6, dt=0.01, dissipation_floor=0.0)
    out = _run(p, np.asarray(p.E_max), np.zeros((50, 6)), np.zeros((50, 6)), np.full((50, 6), 0.5))
    np.testing.assert_allclose(out.h[-1], 1.0)


def test_sustained_force_fills_only_that_dof():
    p = et.make_params(6, dt=0.002)
    T = 3000
    xdot = np.zeros((T, 6)); F_e = np.zeros((T, 6))
    xdot[:, 1] = 0.05                     # robot moves along +y ...
    F_e[:, 1] = 20.0                      # ... pushed along +y: P_in = 1 W
    F_e[:, 2] = 20.0                      # a force on z without motion: no power
    xdot[:, 0] = 0.05; F_e[:, 0] = -20.0  # motion against the force: negative power
    out = _run(p, np.zeros(6), xdot, F_e, np.full((T, 6), 0.1))
    h = np.asarray(out.h[-1])
    assert h[1] > 0.9
    np.testing.assert_array_equal(np.delete(h, 1), 0.0)
    np.testing.assert_array_equal(np.delete(np.asarray(out.E[-1]), 1), 0.0)
    K = np.asarray(out.K[-1])
    assert K[1] < 0.2 * float(p.K_P[1])
    np.testing.assert_allclose(np.delete(K, 1), np.delete(np.asarray(p.K_P), 1))


@pytest.mark.parametrize("variance_map", ["linear", "log"])
def test_higher_variance_empties_faster(variance_map):
    p = et.make_params(3, K_P=1000.0, dt=0.02, variance_map=variance_map)
    s2 = np.array([0.001, 0.1, 1.0])     # Sec. V-A: diag(0.1, 1.0, 0.001) reordered low -> high
    T = 4000
    out = _run(p, np.asarray(p.E_max), np.zeros((T, 3)), np.zeros((T, 3)), np.tile(s2, (T, 1)))
    E = np.asarray(out.E)
    assert np.all(np.diff(E, axis=0) <= 0)
    assert E[-1, 0] > E[-1, 1] >= E[-1, 2]
    t_release = (np.asarray(out.h) > 0).sum(axis=0)   # ticks until h returns to 0
    assert t_release[0] > t_release[1] > t_release[2]
    P_d = np.asarray(out.P_d[0])
    np.testing.assert_allclose(P_d[[0, 2]], [p.P_d_min[0], p.P_d_max[0]], rtol=1e-6)  # clipped ends


def test_dissipation_map_values(x64):
    p = et.make_params(1, K_P=1.0, sigma2_min=1e-4, sigma2_max=1e-2, P_d_min=0.01, P_d_max=0.8)
    lin = et.dissipation(p, jnp.array([[5.05e-3]]))
    np.testing.assert_allclose(lin, 0.01 + 0.79 * 0.5, rtol=1e-12)
    plog = et.make_params(1, K_P=1.0, sigma2_min=1e-4, sigma2_max=1e-2, P_d_min=0.01, P_d_max=0.8, variance_map="log")
    np.testing.assert_allclose(et.dissipation(plog, jnp.array([[1e-3]])), 0.01 + 0.79 * 0.5, rtol=1e-12)
    np.testing.assert_allclose(et.dissipation(plog, jnp.array([[0.0]])), 0.01)


def test_via_points_only_on_triggered_dofs():
    p = et.make_params(6, dt=0.002, h_th=0.8)
    T = 2000
    xdot = np.zeros((T, 6)); F_e = np.zeros((T, 6))
    xdot[:, 3] = 0.2; F_e[:, 3] = 5.0     # strong push on rotation about x
    xdot[:, 0] = 0.02; F_e[:, 0] = 12.0   # moderate push on x: h settles between 0 and h_th
    out = _run(p, np.zeros(6), xdot, F_e, np.full((T, 6), 0.01))
    h, trig = np.asarray(out.h), np.asarray(out.trigger)
    np.testing.assert_array_equal(trig, h >= 0.8)
    assert trig[-1, 3] and not trig[:, 0].any() and h[-1, 0] > 0.05
    assert not np.delete(trig, 3, axis=1).any()

    ev = et.via_point_event(1.25, np.arange(6.0), jax.tree_util.tree_map(lambda a: a[-1], out))
    assert bool(ev.valid)
    np.testing.assert_array_equal(ev.mask, np.arange(6) == 3)


def test_via_point_inserted_into_kmp_is_eq17(x64):
    """Multi-DoF event -> KMP reference point equals eq. 17 (NumPy), prediction passes through it."""
    from cmpjax.primitives import kmp

    rng = np.random.default_rng(0)
    N, M = 20, 4
    s = np.linspace(0, 1, N)
    mu = np.stack([np.sin(2 * s), np.cos(s), s, s**2], axis=1)
    A = rng.normal(size=(N, M, M)); Sig = 1e-2 * (A @ np.swapaxes(A, 1, 2) + np.eye(M))
    ref = kmp.reference(s, mu, Sig, capacity=N + 2)
    kp = kmp.KMPParams(lengthscale=0.1)
    mask = np.array([True, False, True, False])
    x = np.array([0.7, -5.0, 0.9, -5.0])
    s_t = 0.43                                               # between two reference inputs: appended
    ev = et.ViaPointEvent(s=jnp.asarray(s_t), mask=jnp.asarray(mask), x=jnp.asarray(x), valid=jnp.asarray(True))
    new = jax.jit(et.apply_via_points)(kp, ref, ev, 1e-5)
    n = int(np.argmin(np.abs(s - s_t)))
    D = np.diag(mask.astype(float)); I = np.eye(M)
    Sig_bar = (I - D) @ Sig[n] @ (I - D) + 1e-5 * D          # eq. 17
    mu_bar = np.where(mask, x, mu[n])
    k = int(np.nonzero(np.asarray(new.valid) & ~np.asarray(ref.valid))[0][0])
    assert int(np.asarray(new.valid).sum()) == N + 1
    np.testing.assert_allclose(new.s[k, 0], s_t); np.testing.assert_allclose(new.mu[k], mu_bar, atol=1e-12)
    np.testing.assert_allclose(new.sigma[k], Sig_bar, atol=1e-12)
    mean, cov = kmp.predict(kp, new, jnp.array([s_t]))
    np.testing.assert_allclose(np.asarray(mean[0])[mask], x[mask], atol=2e-2)
    assert np.all(np.diag(np.asarray(cov[0]))[mask] < 1e-3)
    none = et.apply_via_points(kp, ref, ev.replace(mask=jnp.zeros(M, bool), valid=jnp.asarray(False)))
    for a, b in zip(jax.tree_util.tree_leaves(none), jax.tree_util.tree_leaves(ref)):
        np.testing.assert_array_equal(a, b)


def test_invalid_input_holds_and_no_nan():
    p = et.make_params(6)
    st = et.init(p, jnp.full(6, 0.7))
    bad = et.Inputs(xdot=jnp.array([jnp.nan, 0, 0, 0, 0, 0.0]), F_e=jnp.full(6, jnp.inf), sigma2=jnp.ones(6))
    st2, out = et.step(p, st, bad)
    np.testing.assert_allclose(st2.E, 0.7)
    assert not bool(out.valid)
    assert all(np.all(np.isfinite(np.asarray(v))) for v in (out.E, out.h, out.K, out.P_in, out.P_d))


def test_shapes_and_bad_input():
    with pytest.raises(ValueError, match="E_max > 0"):
        et.make_params(6, E_max=-1.0, E_star=-2.0)
    with pytest.raises(ValueError, match="E_star < E_max"):
        et.make_params(6, E_star=2.0)
    with pytest.raises(ValueError, match="K_P"):
        et.make_params(3)  # default K_P has 6 entries
    with pytest.raises(ValueError, match="variance_map"):
        et.make_params(6, variance_map="cubic")
    p = et.make_params(6)
    with pytest.raises(ValueError, match="xdot"):
        et.step(p, et.init(p), et.Inputs(xdot=jnp.zeros(5), F_e=jnp.zeros(6), sigma2=jnp.zeros(6)))


def test_jit_vmap_over_params_no_retrace():
    p = et.make_params(6)
    ps = jax.tree_util.tree_map(lambda x: jnp.stack([x, 2 * x]), p)   # a sweep over E_max etc.

    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(params, E, u):
        return jax.vmap(et.step, in_axes=(0, 0, None))(params, et.State(E=E), u)

    u = et.Inputs(xdot=jnp.ones(6), F_e=jnp.ones(6), sigma2=jnp.ones(6))
    st, _ = f(ps, jnp.zeros((2, 6)), u)
    st, _ = f(ps, st.E, u)
    assert st.E.shape == (2, 6)
