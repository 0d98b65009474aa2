"""The closed-form SPD exponential (spd.expm, spd.exp_at, spd.eigvalsh3) against independent truth:
scipy.linalg.expm / logm in float64 on the same (rounded) input, for random, repeated, nearly
repeated, scalar and large-norm spectra, in float32 and float64; finite-difference gradients."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl
from jax.test_util import check_grads

from cmpjax.geometry import spd


def _rot(rng, n):
    Q = np.linalg.qr(rng.normal(size=(n, 3, 3)))[0]
    return Q * np.sign(np.linalg.det(Q))[:, None, None]


def _with_spectrum(rng, ev, n=64):
    Q = _rot(rng, n)
    ev = np.broadcast_to(np.asarray(ev, np.float64), (n, 3))
    return (Q * ev[:, None, :]) @ np.swapaxes(Q, -1, -2)


def _sym(rng, n, scale):
    A = rng.normal(size=(n, 3, 3)) * scale
    return 0.5 * (A + np.swapaxes(A, -1, -2))


def _cases(rng):
    return {
        "random 0.3": _sym(rng, 256, 0.3),
        "random 1": _sym(rng, 256, 1.0),
        "random 3": _sym(rng, 256, 3.0),
        "zero": np.zeros((2, 3, 3)),
        "identity": np.broadcast_to(np.eye(3), (2, 3, 3)),
        "scalar -4 I": -4.0 * np.broadcast_to(np.eye(3), (2, 3, 3)),
        "diagonal": np.stack([np.diag(d) for d in rng.normal(size=(16, 3))]),
        "double low (1, 1, 2)": _with_spectrum(rng, [1.0, 1.0, 2.0]),
        "double high (-1, 2, 2)": _with_spectrum(rng, [-1.0, 2.0, 2.0]),
        "triple (0.7)": _with_spectrum(rng, [0.7, 0.7, 0.7]),
        "gap 1e-5": _with_spectrum(rng, [1.0, 1.0 + 1e-5, 2.0]),
        "gap 1e-8": _with_spectrum(rng, [1.0, 1.0 + 1e-8, 2.0]),
        "near triple 1e-6": _with_spectrum(rng, [1.0, 1.0 + 1e-6, 1.0 + 2e-6]),
        "spread 2e-3": _with_spectrum(rng, [0.5, 0.501, 0.502]),
        "spread 3e-2": _with_spectrum(rng, [0.0, 0.01, 0.03]),
        "large (-20, 0, 20)": _with_spectrum(rng, [-20.0, 0.0, 20.0]),
        "large double (10, 10, -10)": _with_spectrum(rng, [10.0, 10.0, -10.0]),
        "large double (-10, -10, 10)": _with_spectrum(rng, [-10.0, -10.0, 10.0]),
        "large positive (30, 31, 35)": _with_spectrum(rng, [30.0, 31.0, 35.0]),
    }


def _rel_err(got, want):
    got = np.asarray(got, np.float64)
    return np.max(np.linalg.norm(got - want, axis=(-2, -1)) / np.linalg.norm(want, axis=(-2, -1)))


def _ref_expm(X):
    return np.stack([sl.expm(x) for x in np.asarray(X, np.float64)])


def _ref_expm_eigh(X):
    """V e^L V^T from LAPACK's float64 eigh: for symmetric input more accurate than scipy's Pade
    expm, which is off by up to ~6e-13 relative on random matrices of norm ~5."""
    w, V = np.linalg.eigh(np.asarray(X, np.float64))
    return (V * np.exp(w)[..., None, :]) @ np.swapaxes(V, -1, -2)


def test_expm_matches_scipy_all_spectra(dtype, rng):
    """Normwise relative error on the dtype-rounded input, against LAPACK's eigh in float64 (rounding
    level, scaled by the norm: expm's own condition number) and against scipy.linalg.expm (the same
    bound plus scipy's own distance from the eigh reference)."""
    eps = np.finfo(dtype).eps
    for name, X in _cases(rng).items():
        Xd = jnp.asarray(X, dtype)
        want, want_scipy = _ref_expm_eigh(Xd), _ref_expm(Xd)
        norm = max(1.0, float(np.max(np.linalg.norm(np.asarray(X), axis=(-2, -1)))))
        got = spd.expm(Xd)
        assert got.dtype == dtype
        assert _rel_err(got, want) <= 40 * eps * norm, name
        assert _rel_err(got, want_scipy) <= 40 * eps * norm + _rel_err(want_scipy, want), name
        # symmetric by construction
        np.testing.assert_array_equal(np.asarray(got), np.swapaxes(np.asarray(got), -1, -2))


def test_expm_logm_round_trip_and_spd(dtype, rng):
    """logm(expm(S)) = S (scipy's logm as the independent inverse in float64) and expm(S) is SPD
    wherever its condition number is below 1/eps (beyond that no method's rounding keeps it so)."""
    S = _sym(rng, 128, 1.0)
    E = np.asarray(spd.expm(jnp.asarray(S, dtype)), np.float64)
    back = np.stack([sl.logm(e).real for e in E])
    tol = 1e-12 if dtype == np.float64 else 3e-5
    np.testing.assert_allclose(back, np.asarray(jnp.asarray(S, dtype), np.float64), atol=tol)
    np.testing.assert_allclose(spd.logm(spd.expm(jnp.asarray(S, dtype))), S, atol=tol)
    assert np.all(np.linalg.eigvalsh(E)[:, 0] > 0)
    assert np.all(np.asarray(spd.is_spd(E)))


def test_expm_scalar_and_commuting_identities(x64, rng):
    I = np.eye(3)
    for c in (-30.0, -1.0, 0.0, 1e-9, 2.5, 40.0):
        np.testing.assert_allclose(spd.expm(c * I), np.exp(c) * I, rtol=1e-14, atol=0)
    S = _sym(rng, 16, 1.0)
    np.testing.assert_allclose(spd.expm(S) @ spd.expm(-S), np.broadcast_to(I, S.shape), atol=1e-13)
    np.testing.assert_allclose(spd.expm(2 * S), np.asarray(spd.expm(S)) @ np.asarray(spd.expm(S)), rtol=1e-13,
                               atol=1e-13)


def test_expm_float64_huge_norm(x64, rng):
    X = _with_spectrum(rng, [-300.0, 0.0, 300.0], n=16)
    assert _rel_err(spd.expm(X), _ref_expm_eigh(X)) < 1e-13 * 425


def test_eigvalsh3_closed_form(x64, rng):
    for name, X in _cases(rng).items():
        want = np.linalg.eigvalsh(X)
        got = np.asarray(spd.eigvalsh3(X))
        scale = max(1.0, np.abs(want).max())
        # separated eigenvalues to rounding; a double root is split by at most ~sqrt(eps) * spread
        assert np.max(np.abs(got - want)) <= 1e-7 * scale, name
        assert np.all(np.diff(got, axis=-1) >= 0), name


def test_exp_at_matches_scipy(dtype, rng):
    """Exp_B(U) = B expm(B^-1 U) with scipy's general expm, bases of condition number up to 1e3,
    including a base with repeated eigenvalues and a zero tangent."""
    eps = np.finfo(dtype).eps
    A = rng.normal(size=(64, 3, 3))
    B = A @ np.swapaxes(A, -1, -2) * 50 + 300 * np.eye(3)            # stiffness-like, N/m
    B[0] = _with_spectrum(rng, [200.0, 200.0, 800.0], n=1)[0]
    B[1] = 1e3 * _with_spectrum(rng, [1e-3, 1.0, 1.0], n=1)[0]
    C = np.linalg.cholesky(B)
    U = C @ _sym(rng, 64, 1.0) @ np.swapaxes(C, -1, -2)              # whitened tangent of norm ~2
    U[2] = 0.0
    Bd, Ud = (np.asarray(jnp.asarray(x, dtype), np.float64) for x in (B, U))
    want = np.stack([b @ sl.expm(np.linalg.solve(b, u)) for b, u in zip(Bd, Ud)])
    got = spd.exp_at(jnp.asarray(B, dtype), jnp.asarray(U, dtype))
    cond = np.linalg.cond(Bd).max()
    assert _rel_err(got, want) <= 100 * eps * cond
    np.testing.assert_allclose(np.asarray(got[2], np.float64), Bd[2], rtol=50 * eps)
    assert np.all(np.asarray(spd.is_spd(got)))


def test_exp_at_one_base_per_horizon_equals_per_step(x64, rng):
    """A base broadcast over a horizon axis gives the same result as the base repeated per step."""
    A = rng.normal(size=(4, 3, 3))
    B = A @ np.swapaxes(A, -1, -2) + np.eye(3)
    U = _sym(rng, 4 * 7, 0.5).reshape(4, 7, 3, 3)
    np.testing.assert_allclose(spd.exp_at(B[:, None], U), spd.exp_at(np.repeat(B[:, None], 7, 1), U), rtol=1e-13)


def test_exp_at_non_spd_base_is_nan(x64):
    assert np.all(np.isnan(spd.exp_at(-np.eye(3), np.zeros((3, 3)))))
    assert np.all(np.isnan(spd.exp_at(np.diag([1.0, 0.0, 1.0]), np.eye(3))).any())


@pytest.mark.parametrize("where", ["generic", "repeated", "nearly repeated"])
def test_expm_and_exp_at_gradients_match_finite_differences(x64, rng, where):
    A = rng.normal(size=(3, 3))
    base = A @ A.T + 0.5 * np.eye(3)
    if where == "generic":
        S = _sym(rng, 1, 0.7)[0]
    elif where == "repeated":
        S = _with_spectrum(rng, [0.3, 0.3, -0.4], n=1)[0]
        base = _with_spectrum(rng, [2.0, 2.0, 2.0], n=1)[0]
    else:
        S = _with_spectrum(rng, [0.3, 0.3 + 1e-6, -0.4], n=1)[0]
    S, base = jnp.asarray(S), jnp.asarray(base)
    kw = dict(order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6, eps=1e-6)
    check_grads(spd.expm, (S,), **kw)
    check_grads(spd.exp_at, (base, S), **kw)
    # the gradient of a scalar loss through exp_at against central differences on U and on the base
    W = jnp.asarray(rng.normal(size=(3, 3)))
    loss = lambda B, U: jnp.sum(W * spd.exp_at(B, U))
    gB, gU = jax.grad(loss, argnums=(0, 1))(base, S)
    H = jnp.asarray(_sym(rng, 1, 1.0)[0])
    h = 1e-6
    np.testing.assert_allclose(jnp.sum(gU * H), (loss(base, S + h * H) - loss(base, S - h * H)) / (2 * h), rtol=1e-6)
    np.testing.assert_allclose(jnp.sum(gB * H), (loss(base + h * H, S) - loss(base - h * H, S)) / (2 * h), rtol=1e-6)


def test_expm_gradient_finite_float32_at_scalar_matrix():
    I = jnp.eye(3, dtype=jnp.float32)
    for S in (2.0 * I, jnp.zeros((3, 3), jnp.float32)):
        g = jax.grad(lambda X: jnp.sum(jnp.arange(9.0).reshape(3, 3) * spd.expm(X)))(S)
        assert np.all(np.isfinite(g))
        g = jax.grad(lambda U: jnp.sum(spd.exp_at(3.0 * I, U)))(S)
        assert np.all(np.isfinite(g))


def test_expm_under_jit_vmap_and_batch_shapes(rng):
    S = jnp.asarray(_sym(rng, 6, 1.0).reshape(2, 3, 3, 3), jnp.float32)
    ref = spd.expm(S)
    np.testing.assert_allclose(jax.jit(spd.expm)(S), ref, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(jax.vmap(spd.expm)(S), ref, rtol=1e-6, atol=1e-6)
    assert spd.expm(S[0, 0]).shape == (3, 3)
    assert spd.expm(jnp.zeros((0, 3, 3))).shape == (0, 3, 3)
