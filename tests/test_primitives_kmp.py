"""KMP against a plain NumPy implementation of Energy-tanks eqs. 10-11; via-points (eq. 17)."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cmpjax.primitives import kmp

predict = jax.jit(kmp.predict)


def _ref_data(rng, n=25, o=3, diag=False):
    s = np.linspace(0, 1, n)
    mu = np.stack([np.sin(2 * np.pi * s), s ** 2, np.cos(s)], -1)[:, :o]
    if diag:
        sig = np.stack([np.diag(rng.uniform(0.01, 0.1, o)) for _ in range(n)])
    else:
        A = rng.normal(size=(n, o, o)) * 0.1
        sig = A @ np.swapaxes(A, 1, 2) + 0.01 * np.eye(o)
    return s, mu, sig


def _numpy_kmp(p, s, mu, sig, s_star):
    n, o = mu.shape
    k = lambda a, b: np.exp(-0.5 * (a - b) ** 2 / p.lengthscale ** 2)
    K = np.kron(k(s[:, None], s[None, :]), np.eye(o))
    S = np.zeros((n * o, n * o))
    for i in range(n):
        S[i * o:(i + 1) * o, i * o:(i + 1) * o] = sig[i]
    means, covs = [], []
    for x in s_star:
        ks = np.kron(k(x, s)[None, :], np.eye(o))
        means.append(ks @ np.linalg.solve(K + p.lambda1 * S, mu.reshape(-1)))
        covs.append(p.alpha * (np.eye(o) - ks @ np.linalg.solve(K + p.lambda2 * S, ks.T)))
    return np.array(means), np.array(covs)


def test_predict_matches_numpy(x64, rng):
    s, mu, sig = _ref_data(rng)
    p = kmp.KMPParams(lengthscale=0.08)
    ref = kmp.reference(s, mu, sig, capacity=30)       # padding must not change anything
    q = np.linspace(-0.1, 1.1, 17)
    m, c = predict(p, ref, q)
    m0, c0 = _numpy_kmp(p, s, mu, sig, q)
    np.testing.assert_allclose(np.asarray(m), m0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(c), c0, atol=1e-9)


def test_via_point_passes_and_shrinks_covariance(x64, rng):
    s, mu, sig = _ref_data(rng)
    p = kmp.KMPParams(lengthscale=0.08)
    ref = kmp.reference(s, mu, sig, capacity=30)
    sb, mb, gam = 0.53, np.array([0.7, -0.3, 0.2]), 1e-6
    _, c_before = predict(p, ref, [sb])
    ref2 = kmp.insert(p, ref, sb, mb, gam * np.eye(3))
    assert int(ref2.valid.sum()) == 26                   # appended (no input within tol)
    m, c = predict(p, ref2, [sb])
    np.testing.assert_allclose(np.asarray(m[0]), mb, atol=50 * np.sqrt(gam))
    assert np.trace(np.asarray(c[0])) < 0.05 * np.trace(np.asarray(c_before[0]))
    # a second via-point at (nearly) the same input replaces the first
    ref3 = kmp.insert(p, ref2, sb + 1e-4, mb + 0.1, gam * np.eye(3))
    assert int(ref3.valid.sum()) == 26
    np.testing.assert_allclose(np.asarray(predict(p, ref3, [sb])[0][0]), mb + 0.1, atol=50 * np.sqrt(gam))


def test_dof_specific_via_point_leaves_other_dofs(x64, rng):
    s, mu, sig = _ref_data(rng, diag=True)
    p = kmp.KMPParams(lengthscale=0.08, replace_tol=1e-3)
    ref = kmp.reference(s, mu, sig)
    q = np.linspace(0, 1, 41)
    m0, c0 = predict(p, ref, q)
    st = s[12]                                           # correction at a reference input: replace
    sb, mb, Sb = kmp.dof_via_point(ref, st, 1.5, 2, gamma=1e-6)
    np.testing.assert_allclose(np.asarray(mb), [mu[12, 0], mu[12, 1], 1.5])
    Sb_np = sig[12].copy(); Sb_np[2, :] = 0; Sb_np[:, 2] = 0; Sb_np[2, 2] = 1e-6   # eq. 19
    np.testing.assert_allclose(np.asarray(Sb), Sb_np)
    ref2 = kmp.insert(p, ref, sb, mb, Sb)
    m1, c1 = predict(p, ref2, q)
    np.testing.assert_allclose(np.asarray(m1[:, :2]), np.asarray(m0[:, :2]), atol=1e-10)
    np.testing.assert_allclose(np.asarray(c1[:, :2, :2]), np.asarray(c0[:, :2, :2]), atol=1e-10)
    k = int(np.argmin(np.abs(q - st)))
    np.testing.assert_allclose(float(m1[k, 2]), 1.5, atol=1e-2)
    assert c1[k, 2, 2] < 0.1 * c0[k, 2, 2]


def test_jit_no_retrace(rng):
    s, mu, sig = _ref_data(rng, n=12)
    ref = kmp.reference(s, mu, sig, capacity=16)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def correct(p, ref, t, x, m):
        sb, mb, Sb = kmp.dof_via_point(ref, t, x, m)
        ref = kmp.insert(p, ref, sb, mb, Sb)
        return ref, predict(p, ref, jnp.linspace(0, 1, 8))

    p = kmp.KMPParams()
    for i in range(3):
        ref, (m, c) = correct(p, ref, 0.3 + 0.01 * i, 0.5, i % 3)
    assert int(ref.valid.sum()) == 15
    assert np.all(np.isfinite(np.asarray(m))) and np.all(np.isfinite(np.asarray(c)))
    # vmapped over hyperparameters
    ps = jax.vmap(lambda l: kmp.KMPParams(lengthscale=l))(jnp.array([0.05, 0.1]))
    mv, _ = jax.vmap(lambda pp: predict(pp, ref, jnp.linspace(0, 1, 4)))(ps)
    assert mv.shape == (2, 4, 3)


def test_local_diagonal_prediction_matches_the_full_kmp(x64, rng):
    """``predict_diag_local`` against ``predict`` on the whole reference, per output, at the
    energy-tank skill's spacing (length scale 1.4 x the spacing): identical with the whole reference
    as its window, and with a window of 30 of 50 points the means within 1e-3 of the data's scale
    and the derivatives (central differences of the full KMP) within 3%."""
    C, O = 50, 3
    s = np.linspace(0.0, 1.0, C)
    mu = np.cumsum(rng.normal(0, 0.01, (C, O)), 0)
    var = rng.uniform(1e-6, 1e-3, (C, O))
    p = kmp.KMPParams(lengthscale=0.028, lambda1=1e-3, lambda2=1e-2)
    full = lambda q: np.array([kmp.predict(p, kmp.reference(s, mu[:, o:o + 1], var[:, o, None, None]), jnp.array([q]))[0][0, 0]
                               for o in range(O)])
    S = np.tile(s[:, None], (1, O))
    scale = mu.max(0) - mu.min(0)
    h = 1e-6
    for q in (0.0, 0.013, 0.5, 0.731, 1.0):
        fd = (full(q + h) - full(q - h)) / (2 * h)
        m, dm = kmp.predict_diag_local(p, jnp.asarray(S), jnp.asarray(mu), jnp.asarray(var), jnp.asarray(q), C)
        np.testing.assert_allclose(m, full(q), atol=1e-9)
        np.testing.assert_allclose(dm, fd, rtol=1e-4, atol=1e-6)
        m, dm = kmp.predict_diag_local(p, jnp.asarray(S), jnp.asarray(mu), jnp.asarray(var), jnp.asarray(q), 30)
        assert (np.abs(m - full(q)) < 1e-3 * scale).all()
        np.testing.assert_allclose(dm, fd, rtol=0.03, atol=0.03 * np.abs(fd).max())
    with pytest.raises(ValueError, match="window must be"):
        kmp.predict_diag_local(p, jnp.asarray(S), jnp.asarray(mu), jnp.asarray(var), 0.5, C + 1)


def test_non_spd_reference_covariance_is_named():
    s, mu = np.linspace(0, 1, 4), np.zeros((4, 2))
    sig = np.stack([np.eye(2)] * 4)
    sig[2] = [[1.0, 2.0], [2.0, 1.0]]            # symmetric, indefinite
    with pytest.raises(ValueError, match=r"symmetric positive definite; reference point\(s\) \[2\]"):
        kmp.reference(s, mu, sig)
    sig[2] = [[1.0, 0.5], [0.0, 1.0]]            # not symmetric
    with pytest.raises(ValueError, match="symmetric positive definite"):
        kmp.reference(s, mu, sig)
