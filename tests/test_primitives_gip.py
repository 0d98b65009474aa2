"""Geometric GIP decoder (GIPD eqs. 8-11, 14): manifolds, boundary, V round trip, gradients, fit."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sla
from scipy.spatial.transform import Rotation

from cmpjax._precision import matmul_precisions
from cmpjax.primitives import gip, prodmp

CFG = gip.GIPConfig(prodmp.ProDMPConfig(n_basis=6, tau=1.6))
N = CFG.n_params
# jitted once per dtype/shape and shared by the tests (keeps the suite fast)
decode = jax.jit(gip.decode, static_argnums=3)
coords = jax.jit(gip.decode_coords, static_argnums=(3, 4))
vectorize = jax.jit(gip.vectorize)
unvectorize = jax.jit(gip.unvectorize)


def _xyzw(q):
    return np.concatenate([q[..., 1:], q[..., :1]], -1)


def _params(rng, scale=1.0):
    return gip.GIPParams(theta_p=rng.normal(size=(3, N)) * 0.1 * scale, theta_q=rng.normal(size=(3, N)) * 0.3 * scale,
                         theta_K=rng.normal(size=(6, N)) * 100 * scale, theta_n=rng.normal(size=(3, N)) * 0.2 * scale)


def _boundary(rng, t=0.0, K0=None):
    q0 = Rotation.random(random_state=1).as_quat()
    K0 = np.diag([600.0, 900.0, 300.0]) + 40.0 if K0 is None else K0
    return gip.boundary(p=rng.normal(size=3), q=np.r_[q0[3], q0[:3]], K=K0, n=np.array([0.3, -0.2, 0.9]),
                        pdot=rng.normal(size=3) * 0.1, omega=rng.normal(size=3) * 0.3,
                        Kdot=np.array([[20.0, 5, 0], [5, -10, 3], [0, 3, 8]]), ndot=rng.normal(size=3) * 0.2, t=t)


def test_outputs_on_manifolds(rng):
    times = jnp.linspace(0, 1.6, 32)
    P = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), _params(rng, scale=3.0))
    tr = decode(P, _boundary(rng), times, CFG)
    assert tr.p.shape == (32, 3) and tr.q.shape == (32, 4) and tr.K.shape == (32, 3, 3) and tr.n.shape == (32, 3)
    assert tr.q.dtype == jnp.float32
    np.testing.assert_allclose(np.linalg.norm(np.asarray(tr.q), axis=-1), 1.0, atol=1e-6)
    K = np.asarray(tr.K, np.float64)
    np.testing.assert_allclose(K, np.swapaxes(K, -1, -2), atol=1e-3)
    assert np.linalg.eigvalsh(K).min() > 0
    np.testing.assert_allclose(np.linalg.norm(np.asarray(tr.n), axis=-1), 1.0, atol=1e-6)
    P_small = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), _params(rng, scale=1.0))
    tr = decode(P_small, _boundary(rng), times, CFG)
    n0 = np.asarray(_boundary(rng).n)
    assert np.all(np.asarray(tr.n) @ n0 > 0)                     # hemisphere of the chart


def test_boundary_state_exact_and_velocities(x64, rng):
    tb, h = 0.45, 1e-5
    b = _boundary(rng, t=tb)
    P = _params(rng)
    times = np.array([0.0, tb - h, tb, tb + h, 1.2])
    tr = decode(P, b, times, CFG)
    np.testing.assert_allclose(np.asarray(tr.p[2]), np.asarray(b.p), atol=1e-15)
    np.testing.assert_allclose(np.asarray(tr.q[2]), np.asarray(b.q), atol=1e-15)
    np.testing.assert_allclose(np.asarray(tr.K[2]), np.asarray(b.K), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(tr.n[2]), np.asarray(b.n), atol=1e-15)
    _, Xd = coords(P, b, times, CFG, with_velocity=True)
    np.testing.assert_allclose(np.asarray(Xd[2]), np.asarray(gip.boundary_coords(b)[1]), atol=1e-13)
    # physical velocities by finite differences on the manifolds (scipy for the rotation)
    q = np.asarray(tr.q)
    rot = Rotation.from_quat(_xyzw(q[3])) * Rotation.from_quat(_xyzw(q[1])).inv()
    np.testing.assert_allclose(rot.as_rotvec() / (2 * h), np.asarray(b.omega), atol=1e-6)
    np.testing.assert_allclose((np.asarray(tr.p[3]) - np.asarray(tr.p[1])) / (2 * h), np.asarray(b.pdot), atol=1e-6)
    np.testing.assert_allclose((np.asarray(tr.K[3]) - np.asarray(tr.K[1])) / (2 * h), np.asarray(b.Kdot), atol=1e-4)
    n0 = np.asarray(b.n)
    nd = np.asarray(b.ndot) - n0 * (n0 @ np.asarray(b.ndot))
    np.testing.assert_allclose((np.asarray(tr.n[3]) - np.asarray(tr.n[1])) / (2 * h), nd, atol=1e-6)


def test_vectorize_matches_scipy_and_round_trips(x64, rng):
    b = _boundary(rng)
    times = np.linspace(0, 1.6, 10)
    tr = decode(_params(rng), b, times, CFG)
    X = np.asarray(vectorize(tr, b))
    q0, K0, n0 = map(np.asarray, (b.q, b.K, b.n))
    r_ref = (Rotation.from_quat(_xyzw(np.asarray(tr.q))) * Rotation.from_quat(_xyzw(q0)).inv()).as_rotvec()
    np.testing.assert_allclose(X[:, 3:6], r_ref, atol=1e-10)
    Kh, Kih = sla.sqrtm(K0).real, np.linalg.inv(sla.sqrtm(K0).real)
    for k in (0, 4, 9):
        U = Kh @ sla.logm(Kih @ np.asarray(tr.K[k]) @ Kih).real @ Kh
        np.testing.assert_allclose(X[k, 6:9], np.diag(U), rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(X[k, 9:12], np.sqrt(2) * U[[1, 0, 0], [2, 2, 1]], rtol=1e-8, atol=1e-8)
        n = np.asarray(tr.n[k])
        ang = np.arccos(np.clip(n @ n0, -1, 1))
        np.testing.assert_allclose(np.linalg.norm(X[k, 12:]), ang, atol=1e-10)
        np.testing.assert_allclose(X[k, 12:] @ n0, 0.0, atol=1e-12)
    # decode_coords = V(decode(.)), and both round trips
    np.testing.assert_allclose(np.asarray(coords(_params(np.random.default_rng(0)), b, times, CFG)),
                               np.asarray(vectorize(decode(_params(np.random.default_rng(0)), b, times, CFG), b)),
                               atol=1e-9)
    tr2 = unvectorize(X, b)
    for a, c in zip(jax.tree.leaves(tr), jax.tree.leaves(tr2)):
        np.testing.assert_allclose(np.asarray(c), np.asarray(a), rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(np.asarray(vectorize(tr2, b)), X, atol=1e-9)


def test_gradient_finite_and_matches_finite_differences(x64, rng):
    b = _boundary(rng)
    times = np.linspace(0, 1.6, 8)
    target = decode(_params(rng), b, times, CFG)
    w = rng.normal(size=(3, 3))

    def loss(flat, b):
        P = gip.GIPParams.unstack(flat.reshape(15, N))
        tr = gip.decode(P, b, times, CFG)
        return (jnp.mean((tr.p - target.p) ** 2) + jnp.mean(jnp.sum(tr.q * target.q, -1) ** 2)
                + jnp.mean(jnp.einsum("tij,ij->t", tr.K, w)) * 1e-3 + jnp.mean(tr.n @ jnp.array([0.1, 0.5, -0.2])))

    x = np.asarray(_params(rng).stack()).reshape(-1)
    grad = jax.jit(jax.grad(loss))
    g = np.asarray(grad(jnp.asarray(x), b))
    loss = jax.jit(loss)
    assert np.all(np.isfinite(g))
    eps = 1e-6
    for i in rng.choice(x.size, 8, replace=False):
        e = np.zeros_like(x); e[i] = eps
        fd = (float(loss(jnp.asarray(x + e), b)) - float(loss(jnp.asarray(x - e), b))) / (2 * eps)
        np.testing.assert_allclose(g[i], fd, rtol=1e-5, atol=1e-8)
    # at the chart centre with an isotropic K0 (repeated eigenvalues) the gradient stays finite
    b_iso = _boundary(rng, K0=500.0 * np.eye(3))
    g0 = grad(jnp.zeros(15 * N), b_iso)
    assert np.all(np.isfinite(np.asarray(g0))) and np.abs(np.asarray(g0)).max() > 0


def test_fit_recovers_parameters(x64, rng):
    b = _boundary(rng, t=0.2)
    times = np.linspace(0.2, 1.6, 40)
    P = _params(rng)
    tr = decode(P, b, times, CFG)
    est = jax.jit(gip.fit, static_argnums=3)(tr, b, times, CFG)
    np.testing.assert_allclose(np.asarray(est.theta_p), P.theta_p, atol=1e-7)
    np.testing.assert_allclose(np.asarray(est.theta_q), P.theta_q, atol=1e-7)
    np.testing.assert_allclose(np.asarray(est.theta_K), P.theta_K, rtol=1e-7, atol=1e-5)
    n0 = np.asarray(b.n)
    tn = P.theta_n - np.outer(n0, n0) @ P.theta_n                    # eq. 11 projection
    np.testing.assert_allclose(np.asarray(est.theta_n), tn, atol=1e-7)


def test_batched_jit_no_retrace(rng):
    times = jnp.linspace(0, 1.6, 16)
    b = jax.tree.map(lambda a: jnp.asarray(a, jnp.float32), _boundary(rng))

    @jax.jit
    @chex.assert_max_traces(n=1)
    def dec(theta):
        P = gip.GIPParams.unstack(theta)
        return jax.vmap(lambda p: vectorize(decode(p, b, times, CFG), b))(P)

    for i in range(3):
        X = dec(jnp.asarray(rng.normal(size=(4, 15, N)) * 0.1, jnp.float32))
    assert X.shape == (4, 16, 15) and np.all(np.isfinite(np.asarray(X)))
    with pytest.raises(ValueError, match="theta"):
        gip.GIPParams.unstack(jnp.zeros((14, N)))
    with pytest.raises(ValueError, match="q"):
        gip.boundary(np.zeros(3), np.zeros(3), np.eye(3), np.array([0, 0, 1.0]))


def test_decode_and_fit_pin_full_matmul_precision(rng):
    """GPU TF32 matmuls put the decode 24 % off its float64 reference (H100 benchmark); every
    matmul of decode and fit must carry Precision.HIGHEST, whatever the caller's default."""
    b, P = _boundary(rng), _params(rng)
    times = jnp.linspace(0.0, CFG.prodmp.tau, 8)
    with jax.default_matmul_precision("bfloat16"):
        for fn, arg in ((lambda P: gip.decode(P, b, times, CFG), P),
                        (lambda tr: gip.fit(tr, b, times, CFG), gip.decode(P, b, times, CFG))):
            prec = matmul_precisions(fn, arg)
            assert prec and all(p == (jax.lax.Precision.HIGHEST,) * 2 for p in prec), set(map(str, prec))
