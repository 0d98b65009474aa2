"""Tests for cmpjax.learn.gp (DQ-CMP eqs. 12-17) against NumPy / SciPy references."""
import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import multivariate_normal

from cmpjax._precision import matmul_precisions
from cmpjax.learn import gp
from cmpjax.primitives import basis


# ------------------------------------------------------------------ independent NumPy pose helpers
def _qmul(a, b):
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2], -1)


def _dq(p, R):
    """Dual quaternion r + eps 1/2 t r (DQ-CMP eq. 2) from positions (n, 3) and scipy rotations."""
    r = R.as_quat()[..., [3, 0, 1, 2]]                              # scipy xyzw -> wxyz
    t = np.concatenate([np.zeros(p.shape[:-1] + (1,)), p], -1)
    return np.concatenate([r, 0.5 * _qmul(t, r)], -1)


def _dq_mul(a, b):
    return np.concatenate([_qmul(a[..., :4], b[..., :4]),
                           _qmul(a[..., :4], b[..., 4:]) + _qmul(a[..., 4:], b[..., :4])], -1)


def _np_distance(p1, R1, p2, R2):
    """DQ-CMP eq. 14: sqrt(d_arc(1, q_rel)^2 + |t_rel|^2), x_rel = x1^* x2; d_arc = arccos|Re q| (eq. 6)."""
    rel = R1.inv() * R2
    w = np.abs(rel.as_quat()[..., 3])
    t_rel = R1.inv().apply(p2 - p1)
    return np.sqrt(np.arccos(np.clip(w, -1, 1)) ** 2 + np.sum(t_rel**2, -1))


def _poses(rng, n, spread=0.3):
    p = rng.normal(0, spread, (n, 3))
    R = Rotation.from_rotvec(rng.normal(0, 0.8, (n, 3)))
    return p, R, _dq(p, R)


def _np_gram(hyp, pa, Ra, pb, Rb):
    D = np.array([[_np_distance(pa[i], Ra[i], pb[j], Rb[j]) for j in range(len(pb))] for i in range(len(pa))])
    return float(hyp.signal_var) * np.exp(-0.5 * D**2 / float(hyp.lengthscale) ** 2)


def _np_jitter(hyp, K):
    """The documented jitter rule (cmpjax.learn.gp), computed with numpy."""
    return max(0.0, -np.linalg.eigvalsh(K).min()) * (1 + 1e-6) + 1e-9 * float(hyp.signal_var)


# ------------------------------------------------------------------------------------------- kernel
def test_distance_convention_matches_eq14(x64):
    rng = np.random.default_rng(0)
    p1, R1, x1 = _poses(rng, 20)
    p2, R2, x2 = _poses(rng, 20)
    hyp = gp.make_hyper(lengthscale=0.7, signal_var=2.0)
    ref = 2.0 * np.exp(-0.5 * _np_distance(p1, R1, p2, R2) ** 2 / 0.49)
    np.testing.assert_allclose(gp.kernel(hyp, x1, x2), ref, rtol=1e-9)
    np.testing.assert_allclose(gp.kernel(hyp, x1, -x2), ref, rtol=1e-9)        # x and -x: same pose


def test_gram_symmetric_psd():
    rng = np.random.default_rng(1)
    _, _, X = _poses(rng, 40, spread=0.5)
    K = np.asarray(gp.gram(gp.make_hyper(lengthscale=0.4), jnp.asarray(X, jnp.float32)), np.float64)
    np.testing.assert_array_equal(K, K.T)
    np.testing.assert_allclose(np.diag(K), 1.0)
    assert np.linalg.eigvalsh(K).min() > -1e-5
    Kx = np.asarray(gp.kernel(gp.make_hyper(lengthscale=0.4), X[:, None], X[None]))
    np.testing.assert_allclose(Kx, Kx.T, atol=1e-6)                             # the kernel itself is symmetric


def test_kernel_left_invariant(x64):
    rng = np.random.default_rng(2)
    _, _, X1 = _poses(rng, 15)
    _, _, X2 = _poses(rng, 15)
    _, _, A = _poses(rng, 1, spread=2.0)
    hyp = gp.make_hyper(lengthscale=0.5)
    np.testing.assert_allclose(gp.kernel(hyp, _dq_mul(A, X1), _dq_mul(A, X2)), gp.kernel(hyp, X1, X2), rtol=1e-9)
    # ... but not right-invariant in general (it sees translation in the frame of x1)
    assert not np.allclose(gp.kernel(hyp, _dq_mul(X1, A), _dq_mul(X2, A)), gp.kernel(hyp, X1, X2), rtol=1e-3)


# ---------------------------------------------------------------------------------------- posterior
def test_matches_numpy_solve_eq15(x64):
    rng = np.random.default_rng(3)
    pt, Rt, Xt = _poses(rng, 6)                                  # 6 training poses as in DQ-CMP Sec. V-C
    pq, Rq, Xq = _poses(rng, 9)
    Y = rng.normal(size=(6, 10, 6))                              # N_basis x 6 weights per demo
    hyp = gp.make_hyper(lengthscale=0.6, signal_var=1.5, noise_var=1e-2)
    mean, var = gp.predict(gp.condition(hyp, Xt, Y), Xq)
    K = _np_gram(hyp, pt, Rt, pt, Rt)
    K = K + (1e-2 + _np_jitter(hyp, K)) * np.eye(6)
    Ks = _np_gram(hyp, pq, Rq, pt, Rt)
    np.testing.assert_allclose(mean, Ks @ np.linalg.solve(K, Y.reshape(6, -1)), rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(var, 1.5 - np.einsum("qn,qn->q", Ks, np.linalg.solve(K, Ks.T).T), rtol=1e-7, atol=1e-10)


def test_interpolates_as_noise_vanishes(x64):
    rng = np.random.default_rng(4)
    _, _, Xt = _poses(rng, 8)
    Y = rng.normal(size=(8, 3))
    post = gp.condition(gp.make_hyper(lengthscale=0.5, noise_var=1e-10), Xt, Y)
    mean, var = gp.predict(post, Xt)
    np.testing.assert_allclose(mean, Y, atol=1e-6)
    assert np.all(np.asarray(var) < 1e-8)
    _, var_noisy = gp.predict(gp.condition(gp.make_hyper(lengthscale=0.5, noise_var=1e-1), Xt, Y), Xt)
    assert np.all(np.asarray(var_noisy) > 1e-3)
    _, var_far = gp.predict(post, _dq(np.full((1, 3), 50.0), Rotation.identity(1)))
    np.testing.assert_allclose(var_far, 1.0, rtol=1e-9)          # far from data: prior variance


def test_lml_matches_scipy_and_fit_raises_it(x64):
    rng = np.random.default_rng(5)
    pt, Rt, Xt = _poses(rng, 12)
    # targets that truly vary smoothly with pose, two outputs
    Y = np.stack([np.sin(3 * pt[:, 0]) + 0.5 * Rt.as_rotvec()[:, 1], np.cos(2 * pt[:, 1])], 1)
    hyp0 = gp.make_hyper(lengthscale=3.0, signal_var=0.1, noise_var=0.5)
    C = _np_gram(hyp0, pt, Rt, pt, Rt)
    C = C + (0.5 + _np_jitter(hyp0, C)) * np.eye(12)
    ref = sum(multivariate_normal(np.zeros(12), C).logpdf(Y[:, d]) for d in range(2))
    np.testing.assert_allclose(gp.log_marginal_likelihood(hyp0, Xt, Y), ref, rtol=1e-9)
    hyp, trace = gp.fit_hyper(Xt, Y, init=hyp0, steps=150, learning_rate=0.05)
    final = float(gp.log_marginal_likelihood(hyp, Xt, Y))
    assert final > ref + 1.0 and np.all(np.isfinite(np.asarray(trace)))
    assert float(trace[-1]) >= float(trace[0])


def test_fit_float32_and_no_retrace():
    rng = np.random.default_rng(6)
    _, _, Xt = _poses(rng, 10)
    Xt = jnp.asarray(Xt, jnp.float32)
    Y = jnp.asarray(rng.normal(size=(10, 60)), jnp.float32)
    hyp, _ = gp.fit_hyper(Xt, Y, steps=30)
    assert all(np.isfinite(float(v)) for v in jax.tree_util.tree_leaves(hyp))
    post = gp.condition(hyp, Xt, Y)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def f(p, x):
        return gp.predict(p, x)

    m1, _ = f(post, Xt[:4])
    m2, _ = f(post, Xt[4:8])
    assert m1.shape == (4, 60) and m1.dtype == jnp.float32 and np.all(np.isfinite(np.asarray(m2)))


# ------------------------------------------------------------------------------ wrench reconstruction
def test_reconstruct_wrench_eq17(x64):
    rbf = basis.RBF(n_basis=12, alpha_s=3.0)
    rng = np.random.default_rng(7)
    W = rng.normal(size=(2, 6, 12))                                  # (..., 6, N_basis), DoF-major
    s = np.exp(-3.0 * np.linspace(0, 1, 25))
    c, h = basis.centres_widths(rbf)
    psi = np.exp(-h * (s[:, None] - c) ** 2)
    ref = np.einsum("tn,bwn->btw", psi / psi.sum(1, keepdims=True), W)
    np.testing.assert_allclose(gp.reconstruct_wrench(W, s, rbf), ref, rtol=1e-10)

    _, _, Xt = _poses(rng, 6)
    post = gp.condition(gp.make_hyper(noise_var=1e-10), Xt, rng.normal(size=(6, 6, 12)))
    w, f, var = gp.predict_wrench(post, Xt[2], s, rbf)
    np.testing.assert_allclose(f, gp.reconstruct_wrench(w, s, rbf))
    assert w.shape == (6, 12) and f.shape == (25, 6) and var.shape == ()
    with pytest.raises(ValueError, match="N_basis"):
        gp.predict_wrench(post, Xt[2], s, basis.RBF(n_basis=10))


def test_bad_input():
    with pytest.raises(ValueError, match="lengthscale"):
        gp.make_hyper(lengthscale=0.0)
    with pytest.raises(ValueError, match="X"):
        gp.condition(gp.make_hyper(), jnp.zeros((3, 7)), jnp.zeros(3))
    with pytest.raises(ValueError, match="rows"):
        gp.condition(gp.make_hyper(), jnp.tile(jnp.eye(8)[0], (3, 1)), jnp.zeros(4))
    with pytest.raises(ValueError, match="not a unit dual quaternion"):
        gp.condition(gp.make_hyper(), jnp.zeros((3, 8)), jnp.zeros(3))


def test_predict_and_wrench_reconstruction_pin_full_matmul_precision():
    """On an H100 (TF32 matmuls) the posterior mean for 300 poses differed from scikit-learn's by
    0.79 (CPU: 2e-3); the GP's matmuls (posterior mean/variance, eq. 17's reconstruction) must run
    at Precision.HIGHEST whatever the caller's default."""
    rng = np.random.default_rng(0)
    X = jnp.asarray(_poses(rng, 5)[2], jnp.float32)
    Y = jnp.asarray(rng.normal(size=(5, 3)), jnp.float32)
    hyp = gp.make_hyper()
    W, s = jnp.asarray(rng.normal(size=(6, 4)), jnp.float32), jnp.linspace(1.0, 0.1, 7)
    with jax.default_matmul_precision("bfloat16"):
        for fn, args in ((lambda X, Y: gp.predict(gp.condition(hyp, X, Y), X), (X, Y)),
                         (lambda W, s: gp.reconstruct_wrench(W, s, basis.RBF(n_basis=4)), (W, s))):
            prec = matmul_precisions(fn, *args)
            assert prec and all(p == (jax.lax.Precision.HIGHEST,) * 2 for p in prec), set(map(str, prec))


# -------------------------------------------------- wrench primitives -> GP -> wrench (DQ-CMP Fig. 1)
def test_wrench_primitives_through_the_gp_reproduce_a_training_wrench(x64):
    """Fit wrench primitives (eq. 11) to recordings from 6 start poses, condition the GP on their
    flattened weights (eqs. 15-16), predict at a training pose and reconstruct (eq. 17): the
    recorded wrench comes back to the primitive's fit error (the layouts agree)."""
    from cmpjax.primitives import wrench_primitive as wp
    from cmpjax.primitives.phase import phase
    rng = np.random.default_rng(11)
    p, R, X = _poses(rng, 6, spread=0.2)
    dt, T, rbf = 0.01, 200, basis.RBF(n_basis=25, alpha_s=3.0)
    t = np.arange(T) * dt
    tau = (T - 1) * dt
    # a smooth recording per pose: a peeling force profile whose size and timing depend on the pose
    bump = lambda c, w: np.exp(-0.5 * ((t - c) / w) ** 2)
    rec = np.stack([np.stack([a * bump(1.0 + 0.3 * p[i, 0], 0.3) for a in (3.0 + p[i, 1], -2.0, 5.0 + p[i, 2],
                                                                          0.2, -0.1, 0.05 * (i + 1))], -1)
                    for i in range(6)])                                            # (6, T, 6) N, Nm
    W = wp.fit(rbf, jnp.asarray(rec), dt)                                          # (6 poses, 6, N)
    fit_err = np.abs(np.asarray(wp.evaluate(rbf, W, t, tau)) - rec).max()
    post = gp.condition(gp.make_hyper(lengthscale=0.5, noise_var=1e-10), X, wp.flatten_weights(W))
    s = phase(jnp.asarray(t), tau, rbf.alpha_s)
    for i in (0, 3):
        w, f, var = gp.predict_wrench(post, X[i], s, rbf)
        np.testing.assert_allclose(w, W[i], atol=1e-5)
        assert np.abs(np.asarray(f) - rec[i]).max() <= fit_err + 1e-4
        assert float(var) < 1e-6


def test_conditioning_is_well_posed_on_many_pose_sets(x64):
    """The eq. 13-14 kernel is indefinite on large pose sets (checked with numpy); with the jitter
    rule every set conditions (finite Cholesky factor), the jitter is exactly what the spectrum
    needs, and where the Gram is PSD (six spread-out poses) it stays at its floor."""
    rng = np.random.default_rng(3)
    hyp = gp.make_hyper(lengthscale=0.8, signal_var=1.0, noise_var=1e-6)
    indefinite = 0
    for n in (6, 50, 200, 200, 200):
        p, R, X = _poses(rng, n, spread=0.5)
        K = _np_gram(hyp, p, R, p, R)
        lam = np.linalg.eigvalsh(K).min()
        indefinite += lam < -1e-9
        post = gp.condition(hyp, X, rng.normal(size=(n, 3)))
        L = np.asarray(post.chol)
        assert np.all(np.isfinite(L)) and np.all(np.diag(L) > 0), n
        np.testing.assert_allclose(float(post.jitter), max(0.0, -lam) * (1 + 1e-6) + 1e-9, rtol=1e-6, atol=1e-12)
        assert np.linalg.eigvalsh(K + (1e-6 + float(post.jitter)) * np.eye(n)).min() > 0
        if n == 6:
            assert float(post.jitter) == pytest.approx(1e-9)
    assert indefinite >= 1                                                       # the rule is needed


def test_non_unit_poses_and_bad_targets_are_named():
    rng = np.random.default_rng(0)
    X = np.asarray(_poses(rng, 4)[2])
    bad = X.copy()
    bad[2, :4] *= 1.1
    with pytest.raises(ValueError, match=r"X\[2\] is not a unit dual quaternion"):
        gp.condition(gp.make_hyper(), bad, np.zeros(4))
    bad = X.copy()
    bad[1, 4:] += 0.3 * bad[1, :4]                                               # r . d != 0
    with pytest.raises(ValueError, match=r"X\[1\] is not a unit dual quaternion"):
        gp.fit_hyper(bad, np.zeros(4), steps=2)
    with pytest.raises(ValueError, match="NaN or inf"):
        gp.condition(gp.make_hyper(), X, np.array([0.0, np.nan, 0.0, 0.0]))
