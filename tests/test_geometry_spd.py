"""cmpjax.geometry.spd against scipy.linalg (logm, expm, sqrtm, eigh), invariants and finite differences."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sl
from jax.test_util import check_grads

from cmpjax.geometry import spd


def _rand_spd(rng, n, lo=0.2):
    A = rng.normal(size=(n, 3, 3))
    return A @ np.swapaxes(A, -1, -2) + lo * np.eye(3)


def _rand_sym(rng, n, scale=1.0):
    A = rng.normal(size=(n, 3, 3)) * scale
    return 0.5 * (A + np.swapaxes(A, -1, -2))


# ---------------------------------------------------------------- against scipy (float64)
def test_matrix_functions_match_scipy(x64, rng):
    S = _rand_spd(rng, 8)
    H = _rand_sym(rng, 8)
    np.testing.assert_allclose(spd.sqrtm(S), np.stack([sl.sqrtm(s) for s in S]), atol=1e-12)
    np.testing.assert_allclose(spd.inv_sqrtm(S), np.stack([np.linalg.inv(sl.sqrtm(s)) for s in S]), atol=1e-10)
    np.testing.assert_allclose(spd.logm(S), np.stack([sl.logm(s) for s in S]).real, atol=1e-12)
    np.testing.assert_allclose(spd.expm(H), np.stack([sl.expm(h) for h in H]), rtol=1e-12, atol=1e-12)


def test_jacobi_eigh3_matches_lapack_including_degenerate_spectra(x64, rng):
    """eigh3 (elementwise Jacobi, any batch on any backend) against numpy's LAPACK eigh."""
    S = _rand_sym(rng, 64)
    Q = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    S[0], S[1], S[2], S[3] = np.eye(3), np.diag([1.0, 1.0, 2.0]), Q @ np.diag([3.0, 3.0, -1.0]) @ Q.T, 0.0
    S[4] = Q @ np.diag([1e-8, 1.0, 1e6]) @ Q.T                         # condition number 1e14
    w, V = spd.eigh3(S.reshape(8, 8, 3, 3))
    w, V = np.asarray(w).reshape(64, 3), np.asarray(V).reshape(64, 3, 3)
    ref = np.linalg.eigvalsh(S)
    np.testing.assert_allclose(w, ref, atol=1e-12 * max(1.0, np.abs(ref).max()))
    np.testing.assert_allclose(np.swapaxes(V, -1, -2) @ V, np.broadcast_to(np.eye(3), V.shape), atol=1e-13)
    np.testing.assert_allclose((V * w[:, None, :]) @ np.swapaxes(V, -1, -2), S, atol=1e-9)
    S[5] = -np.eye(3)
    assert list(np.asarray(spd.is_spd(S[:6]))) == [True, True, False, False, True, False]


def test_exp_log_at_match_scipy(x64, rng):
    """Independent closed forms Exp_B(U) = B expm(B^-1 U), Log_B(K) = B logm(B^-1 K) (non-symmetric scipy)."""
    B, K = _rand_spd(rng, 8), _rand_spd(rng, 8)
    U = _rand_sym(rng, 8)
    ref_exp = np.stack([b @ sl.expm(np.linalg.solve(b, u)) for b, u in zip(B, U)])
    ref_log = np.stack([b @ sl.logm(np.linalg.solve(b, k)).real for b, k in zip(B, K)])
    np.testing.assert_allclose(spd.exp_at(B, U), ref_exp, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(spd.log_at(B, K), ref_log, atol=1e-10)


def test_airm_distance_matches_generalized_eigenvalues(x64, rng):
    A, B = _rand_spd(rng, 8), _rand_spd(rng, 8)
    ref = np.array([np.sum(np.log(sl.eigh(b, a, eigvals_only=True)) ** 2) for a, b in zip(A, B)])
    np.testing.assert_allclose(spd.airm_distance_sq(A, B), ref, rtol=1e-10)
    np.testing.assert_allclose(spd.airm_distance(A, B), np.sqrt(ref), rtol=1e-10)
    np.testing.assert_allclose(spd.airm_distance(A, B), spd.airm_distance(B, A), rtol=1e-10)
    W = rng.normal(size=(8, 3, 3))  # affine invariance
    WAW, WBW = W @ A @ np.swapaxes(W, -1, -2), W @ B @ np.swapaxes(W, -1, -2)
    np.testing.assert_allclose(spd.airm_distance(WAW, WBW), np.sqrt(ref), rtol=1e-8)
    # |Log_A(B)| in the AIRM metric at A equals the distance
    U = np.asarray(spd.log_at(A, B))
    Ai = np.linalg.inv(A)
    np.testing.assert_allclose(np.einsum("nij,njk,nkl,nli->n", Ai, U, Ai, U), ref, rtol=1e-9)


# ---------------------------------------------------------------- round trips, Mandel
def test_round_trips(dtype, rng):
    rtol = 2e-4 if dtype == np.float32 else 1e-10
    B = jnp.asarray(_rand_spd(rng, 8, lo=0.5), dtype)
    K = jnp.asarray(_rand_spd(rng, 8, lo=0.5), dtype)
    U = jnp.asarray(_rand_sym(rng, 8, 0.3), dtype)
    scale = np.max(np.abs(np.asarray(K, np.float64)))
    np.testing.assert_allclose(spd.exp_at(B, spd.log_at(B, K)), K, atol=rtol * scale)
    np.testing.assert_allclose(spd.log_at(B, spd.exp_at(B, U)), U, atol=rtol * 10 * scale)
    np.testing.assert_allclose(spd.expm(spd.logm(K)), K, atol=rtol * scale)
    S2 = spd.sqrtm(K)
    np.testing.assert_allclose(S2 @ S2, K, atol=rtol * scale)
    np.testing.assert_allclose(spd.inv_sqrtm(K) @ K @ spd.inv_sqrtm(K), np.broadcast_to(np.eye(3), K.shape),
                               atol=rtol * 10)
    np.testing.assert_allclose(spd.exp_at(B, jnp.zeros_like(B)), B, atol=rtol * scale)
    assert spd.exp_at(B, U).dtype == dtype and spd.airm_distance(B, K).dtype == dtype


def test_mandel(x64, rng):
    S = _rand_sym(rng, 8)
    v = np.asarray(spd.to_mandel(S))
    np.testing.assert_allclose(v[:, :3], np.diagonal(S, axis1=-2, axis2=-1))
    np.testing.assert_allclose(v[:, 3:], np.sqrt(2) * np.stack([S[:, 1, 2], S[:, 0, 2], S[:, 0, 1]], -1))
    np.testing.assert_allclose(spd.from_mandel(v), S, atol=1e-14)
    np.testing.assert_allclose(spd.to_mandel(spd.from_mandel(v)), v, atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(v, axis=-1), np.linalg.norm(S, axis=(-2, -1)), rtol=1e-13)  # isometry
    # GIPD eq. 10: the Mandel vector of Log_B(K) round-trips to K
    B, K = _rand_spd(rng, 5), _rand_spd(rng, 5)
    np.testing.assert_allclose(spd.exp_at(B, spd.from_mandel(spd.to_mandel(spd.log_at(B, K)))), K, rtol=1e-9,
                               atol=1e-9)


# ---------------------------------------------------------------- validity, projection, non-symmetric input
def test_is_spd_and_project(x64, rng):
    K = _rand_spd(rng, 8)
    bad = K - 20.0 * np.eye(3)
    nonsym = K + np.array([[0, 1.0, 0], [0, 0, 0], [0, 0, 0]])
    nan = K.copy()
    nan[0, 0, 0] = np.nan
    assert np.all(spd.is_spd(K))
    assert not np.any(spd.is_spd(bad))
    assert not np.any(spd.is_spd(nonsym)) and not spd.is_spd(nan[0])
    lam = np.linalg.eigvalsh(K)
    assert np.all(spd.is_spd(K, eig_min=lam.min() - 1e-9)) and not np.any(spd.is_spd(K, eig_min=lam.max() + 1e-9))
    P = np.asarray(spd.project_spd(bad, 0.5))
    w, V = np.linalg.eigh(bad)
    np.testing.assert_allclose(P, (V * np.maximum(w, 0.5)[:, None, :]) @ np.swapaxes(V, -1, -2), atol=1e-12)
    assert np.all(spd.is_spd(P, eig_min=0.5 - 1e-9))
    np.testing.assert_allclose(spd.project_spd(K, 1e-3 * lam.min()), K, atol=1e-12)  # already SPD: unchanged
    # traced, per-matrix floor
    floors = jnp.linspace(0.1, 0.6, 8)
    np.testing.assert_allclose(np.linalg.eigvalsh(jax.jit(spd.project_spd)(bad, floors))[:, 0], floors, atol=1e-12)
    assert np.all(np.isfinite(jax.grad(lambda f: spd.project_spd(bad[0], f).sum())(0.5)))


def test_non_symmetric_input_is_symmetrised_and_non_spd_gives_nan(x64, rng):
    K = _rand_spd(rng, 5)
    N = rng.normal(size=(5, 3, 3)) * 0.1
    N = N - np.swapaxes(N, -1, -2)  # antisymmetric perturbation
    for f in (spd.sqrtm, spd.inv_sqrtm, spd.logm, spd.expm, spd.to_mandel):
        np.testing.assert_allclose(f(K + N), f(K), atol=1e-12)
    np.testing.assert_allclose(spd.airm_distance(K + N, K), 0.0, atol=1e-7)
    neg = K - 30.0 * np.eye(3)
    assert np.all(np.isnan(spd.logm(neg)).any(axis=(-2, -1)))
    assert np.all(np.isnan(spd.airm_distance(neg, K)))


@pytest.mark.parametrize("fn,args,name", [
    (spd.sqrtm, (np.eye(4),), "S"),
    (spd.exp_at, (np.eye(3)[:2], np.eye(3)), "base"),
    (spd.exp_at, (np.eye(3), np.zeros(6)), "U"),
    (spd.log_at, (np.eye(3), np.ones((3, 2))), "K"),
    (spd.airm_distance_sq, (np.eye(3), np.eye(2)), "B"),
    (spd.from_mandel, (np.zeros(5),), "v"),
    (spd.is_spd, (np.zeros(3),), "K"),
])
def test_bad_shapes_raise(fn, args, name):
    with pytest.raises(ValueError, match=rf"^{name} must have shape"):
        fn(*args)


# ---------------------------------------------------------------- gradients
# float64 variant is marked slow (same code path, only compile time); float32 is the control-path default.
@pytest.mark.parametrize("dtype", ["float32", pytest.param("float64", marks=pytest.mark.slow)], indirect=True)
def test_grads_finite_at_repeated_eigenvalues(dtype):
    I = jnp.eye(3, dtype=dtype)
    D = jnp.diag(jnp.asarray([2.0, 2.0, 5.0], dtype))  # partly repeated
    W = jnp.asarray(np.arange(9.0).reshape(3, 3) / 9.0, dtype)

    def grads(S):
        return [
            jax.grad(lambda X: jnp.sum(W * spd.logm(X)))(S),
            jax.grad(lambda X: jnp.sum(W * spd.sqrtm(X)))(S),
            jax.grad(lambda X: jnp.sum(W * spd.inv_sqrtm(X)))(S),
            jax.grad(lambda X: jnp.sum(W * spd.expm(X)))(S),
            jax.grad(lambda X: spd.airm_distance_sq(X, S))(S),  # A == B
            jax.grad(lambda X: spd.airm_distance(S, X))(S),
            jax.grad(lambda X: jnp.sum(W * spd.log_at(S, X)))(S),
            jax.grad(lambda X: jnp.sum(W * spd.log_at(X, S)))(S),
            jax.grad(lambda U: jnp.sum(W * spd.exp_at(S, U)))(jnp.zeros_like(S)),
            jax.grad(lambda X: jnp.sum(W * spd.project_spd(X, 1.0)))(S),
        ]

    for S in (2.0 * I, D):
        for i, g in enumerate(grads(S)):
            assert np.all(np.isfinite(g)), (i, g)


def test_daleckii_krein_closed_forms_at_scalar_matrix(x64, rng):
    """At S = c I: d logm[H] = H / c, d sqrtm[H] = H / (2 sqrt c), d expm[H] = e^c H."""
    c = 2.5
    H = jnp.asarray(_rand_sym(rng, 1)[0])
    S = c * jnp.eye(3)
    for f, scale in ((spd.logm, 1 / c), (spd.sqrtm, 0.5 / np.sqrt(c)), (spd.expm, np.exp(c)),
                     (spd.inv_sqrtm, -0.5 * c ** -1.5)):
        _, t = jax.jvp(f, (S,), (H,))
        np.testing.assert_allclose(t, scale * H, atol=1e-12)
    # gradient of the squared distance vanishes at A == B
    g = jax.grad(lambda X: spd.airm_distance_sq(X, S))(S)
    np.testing.assert_allclose(g, 0.0, atol=1e-12)


def test_grads_match_finite_differences(x64, rng):
    A, B = (jnp.asarray(x) for x in _rand_spd(rng, 2, lo=0.5))
    U = jnp.asarray(_rand_sym(rng, 1, 0.3)[0])
    near = jnp.diag(jnp.asarray([1.0, 1.0 + 1e-5, 2.0]))  # nearly repeated: series branches
    kw = dict(order=1, modes=("fwd", "rev"), atol=1e-6, rtol=1e-6, eps=1e-6)
    for f in (spd.sqrtm, spd.inv_sqrtm, spd.logm, spd.expm):
        check_grads(f, (A,), **kw)
    check_grads(spd.logm, (near,), **kw)
    check_grads(spd.expm, (near,), **kw)
    check_grads(spd.exp_at, (A, U), **kw)
    check_grads(spd.log_at, (A, B), **kw)
    check_grads(spd.airm_distance, (A, B), **kw)
    check_grads(spd.to_mandel, (U,), **kw)
    check_grads(spd.from_mandel, (spd.to_mandel(U),), **kw)
    check_grads(lambda K: spd.project_spd(K, 1.0), (A - 1.7 * jnp.eye(3),), **kw)


# ---------------------------------------------------------------- broadcasting and retracing
@pytest.mark.parametrize("shape", [(), (5,), (2, 3)])
def test_broadcasting(shape, x64, rng):
    n = int(np.prod(shape))
    A = _rand_spd(rng, max(n, 1))[:n]
    B = _rand_spd(rng, max(n, 1))[:n]
    d = np.asarray(spd.airm_distance(A, B))
    U = np.asarray(spd.log_at(A, B))
    As, Bs = A.reshape(shape + (3, 3)), B.reshape(shape + (3, 3))
    np.testing.assert_allclose(spd.airm_distance(As, Bs), d.reshape(shape), rtol=1e-10)
    np.testing.assert_allclose(spd.log_at(As, Bs), U.reshape(shape + (3, 3)), atol=1e-10)
    assert spd.exp_at(As, U.reshape(shape + (3, 3))).shape == shape + (3, 3)
    assert spd.to_mandel(As).shape == shape + (6,)
    assert spd.from_mandel(spd.to_mandel(As)).shape == shape + (3, 3)
    assert spd.is_spd(As).shape == shape
    assert spd.project_spd(As, 0.1).shape == shape + (3, 3)
    assert spd.log_at(np.eye(3), Bs).shape == shape + (3, 3)  # one base against a batch


def test_no_retracing(rng):
    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(B, K):
        return spd.exp_at(B, spd.log_at(B, K)), spd.airm_distance(B, K), spd.to_mandel(K)

    B = jnp.asarray(_rand_spd(rng, 5), jnp.float32)
    for _ in range(3):
        jax.block_until_ready(f(B, jnp.asarray(_rand_spd(rng, 5), jnp.float32)))
    chex.clear_trace_counter()


def test_clip_spd_matches_numpy_eigen_clip(x64, rng):
    """clip_spd equals V clip(L) V^T from numpy's eigh; inside-range matrices pass unchanged."""
    K = _rand_spd(rng, 16, lo=0.05) * 1500.0          # eigenvalues spread below, inside and above
    lo, hi = 300.0, 1500.0
    w, V = np.linalg.eigh(K)
    want = (V * np.clip(w, lo, hi)[:, None, :]) @ np.swapaxes(V, -1, -2)
    got = np.asarray(jax.jit(spd.clip_spd)(K, lo, hi))
    np.testing.assert_allclose(got, want, atol=1e-8 * hi)
    lam = np.linalg.eigvalsh(got)
    assert lam.min() >= lo - 1e-8 and lam.max() <= hi + 1e-8
    inside = (V * np.clip(w, 400.0, 1400.0)[:, None, :]) @ np.swapaxes(V, -1, -2)
    np.testing.assert_allclose(spd.clip_spd(inside, lo, hi), inside, atol=1e-8 * hi)


def test_floored_airm_distance_is_finite_for_a_near_singular_prediction(rng):
    """float32, as in training: a prediction with an eigenvalue of 1e-8 (an untrained network's
    stiffness) gives the distance of its projection onto eigenvalues >= the floor (scipy's
    generalized eigenvalues) and a finite gradient; a well-conditioned one the plain value exactly."""
    B = _rand_spd(rng, 6).astype(np.float32)
    V = np.linalg.qr(rng.normal(size=(6, 3, 3)))[0]
    w = np.array([1e-8, 0.5, 2.0])
    A = (V * w) @ np.swapaxes(V, -1, -2)
    floor = 1e-3
    A_proj = (V * np.maximum(w, floor)) @ np.swapaxes(V, -1, -2)
    ref = np.array([np.sum(np.log(sl.eigh(b, a, eigvals_only=True)) ** 2) for a, b in zip(A_proj, B.astype(float))])
    A32 = jnp.asarray(A, jnp.float32)
    got = jax.jit(lambda a, b: spd.airm_distance_sq(a, b, eig_floor=floor))(A32, B)
    np.testing.assert_allclose(got, ref, rtol=2e-3)
    g = jax.jit(jax.grad(lambda a: spd.airm_distance_sq(a, B, eig_floor=floor).sum()))(A32)
    assert np.isfinite(np.asarray(g)).all()
    good = _rand_spd(rng, 6).astype(np.float32)
    np.testing.assert_array_equal(spd.airm_distance_sq(good, B, eig_floor=floor), spd.airm_distance_sq(good, B))


def test_ceiling_keeps_the_airm_distance_finite_for_a_huge_prediction(rng):
    """float32, as in training: a prediction with eigenvalues 0.2, 1.8 and 3e7 (an untrained network
    decoding from a perturbed chart) gives a finite distance and gradient with ``eig_ceil`` (NaN
    without), near the float64 distance to its eigenvalue clip (the 3e7 entries' rounding, ~3 in
    absolute terms, is all float32 knows of the small eigenvalues); below the ceiling nothing changes."""
    B = _rand_spd(rng, 4).astype(np.float32)
    V = np.linalg.qr(rng.normal(size=(4, 3, 3)))[0]
    w = np.array([0.2, 1.8, 3e7])
    A32 = jnp.asarray((V * w) @ np.swapaxes(V, -1, -2), jnp.float32)
    lo, hi = 1e-3, 1e3
    f = jax.jit(lambda a: spd.airm_distance_sq(a, B, eig_floor=lo, eig_ceil=hi))
    got = np.asarray(f(A32))
    A_clip = (V * np.clip(w, lo, hi)) @ np.swapaxes(V, -1, -2)
    ref = np.array([np.sum(np.log(sl.eigh(b, a, eigvals_only=True)) ** 2) for a, b in zip(A_clip, B.astype(float))])
    assert np.isfinite(got).all()
    np.testing.assert_allclose(got, ref, rtol=0.2)
    assert np.isfinite(np.asarray(jax.grad(lambda a: f(a).sum())(A32))).all()
    good = jnp.asarray(_rand_spd(rng, 4), jnp.float32)
    np.testing.assert_array_equal(spd.airm_distance_sq(good, B, eig_floor=lo, eig_ceil=hi),
                                  spd.airm_distance_sq(good, B, eig_floor=lo))
    with pytest.raises(ValueError, match="eig_ceil needs eig_floor"):
        spd.airm_distance_sq(good, B, eig_ceil=hi)


def test_clip_spd_of_a_huge_float32_matrix_stays_in_range(rng):
    """One eigendecomposition: clipping eigenvalues (0.2, 1.8, 3e7) to [1e-3, 1e3] in float32 gives
    eigenvalues in the range (numpy, float64), where a floor-then-ceiling projection gave -0.8."""
    V = np.linalg.qr(rng.normal(size=(8, 3, 3)))[0]
    K = jnp.asarray((V * np.array([0.2, 1.8, 3e7])) @ np.swapaxes(V, -1, -2), jnp.float32)
    lam = np.linalg.eigvalsh(np.asarray(jax.jit(spd.clip_spd)(K, 1e-3, 1e3), np.float64))
    assert lam.min() >= 1e-3 * (1 - 1e-3) and lam.max() <= 1e3 * (1 + 1e-5)


def test_clip_spd_gradients_match_finite_differences(x64, rng):
    """The Daleckii-Krein tangent in K and the clipped eigenvalues' tangents in the bounds, against
    central finite differences (eigenvalues below, inside and above the range, well separated)."""
    V = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    K = jnp.asarray((V * np.array([0.1, 1.0, 9.0])) @ V.T)
    check_grads(lambda k, lo, hi: spd.clip_spd(k, lo, hi), (K, 0.5, 4.0), order=1, modes=("fwd", "rev"), eps=1e-6)
