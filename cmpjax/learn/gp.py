"""Gaussian-process regression on SE(3) with a dual-quaternion kernel (DQ-CMP Sec. IV-D, eqs. 12-17).

Each wrench-primitive weight is a zero-mean GP over the starting pose ``x_0`` (a unit dual
quaternion ``(..., 8)``, DQ-CMP eq. 12) with the squared-exponential kernel on the dual-quaternion
distance (eqs. 13-14, arc metric eq. 6):

    k(x, x') = sigma_f^2 exp(-d(x, x')^2 / (2 l^2)),  d = dual_quaternion.distance(x, x'),

where ``d`` depends on the relative pose ``x^* x'`` only, so the kernel is left-invariant. All ``D``
outputs (e.g. ``N_basis x 6`` wrench weights) share the kernel and hyperparameters: one Cholesky
factor of ``K + sigma_n^2 I`` serves every output (eqs. 15-16). Hyperparameters are fitted by
maximising the log marginal likelihood (summed over outputs) with optax. The predicted weights give
the wrench profile by eq. 17 (:func:`reconstruct_wrench`), in the DoF-major ``(6, N_basis)`` layout
of :mod:`cmpjax.primitives.wrench_primitive` (its ``flatten_weights`` are the GP's targets). The
array functions are jitted (shape errors still raise ``ValueError`` at trace time).

**Positive definiteness.** A squared-exponential of a non-Euclidean distance is not a positive
definite kernel in general, and eq. 14's SE(3) distance is no exception: the Gram matrix of many
poses has negative eigenvalues, so ``K + sigma_n^2 I`` can have no Cholesky factor. Conditioning
therefore shifts the spectrum (a reconstruction, the paper is silent): ``A = K + (sigma_n^2 + j) I``
with the jitter ``j = max(0, -lambda_min(K)) (1 + 1e-6) + 1e-9 sigma_f^2``, i.e. the GP of the
kernel ``k + j delta`` (white noise raised by ``j``), which is positive definite on the training
set. ``j`` is 0 up to the floor whenever ``K`` is positive semi-definite (e.g. six well-separated
training poses, the paper's setting), and it is stored in :class:`GPPosterior` (``jitter``).
"""
from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct

from cmpjax._checks import trailing
from cmpjax._precision import full_precision
from cmpjax.geometry import dual_quaternion
from cmpjax.primitives import basis


@struct.dataclass
class GPHyper:
    """Log-hyperparameters (unconstrained, so gradient steps keep them positive); scalars.

    Attributes:
      log_lengthscale: ``ln l_f`` (l_f in the units of the distance: rad-like mix of rad and m).
      log_signal_var: ``ln sigma_f^2``.  log_noise_var: ``ln sigma_n^2``.
    """

    log_lengthscale: jnp.ndarray
    log_signal_var: jnp.ndarray
    log_noise_var: jnp.ndarray

    @property
    def lengthscale(self):
        return jnp.exp(self.log_lengthscale)

    @property
    def signal_var(self):
        return jnp.exp(self.log_signal_var)

    @property
    def noise_var(self):
        return jnp.exp(self.log_noise_var)


def make_hyper(lengthscale=0.5, signal_var=1.0, noise_var=1e-4, dtype=None) -> GPHyper:
    """:class:`GPHyper` from positive values (``ValueError`` otherwise)."""
    vals = dict(lengthscale=lengthscale, signal_var=signal_var, noise_var=noise_var)
    for k, v in vals.items():
        if not float(v) > 0:
            raise ValueError(f"{k} must be > 0, got {v!r}")
    dtype = dtype or jnp.zeros(()).dtype
    return GPHyper(*(jnp.log(jnp.asarray(v, dtype)) for v in vals.values()))


def kernel_from_distance(hyper: GPHyper, d) -> jnp.ndarray:
    """Squared-exponential kernel of a distance, DQ-CMP eq. 13: ``sigma_f^2 exp(-d^2 / (2 l^2))``."""
    return hyper.signal_var * jnp.exp(-0.5 * (d / hyper.lengthscale) ** 2)


@jax.jit
def kernel(hyper: GPHyper, x1, x2) -> jnp.ndarray:
    """Dual-quaternion SE(3) kernel ``k(x1, x2)``, DQ-CMP eqs. 13-14; poses ``(..., 8)`` -> ``(...)``."""
    x1 = trailing("x1", x1, (8,))
    x2 = trailing("x2", x2, (8,))
    return kernel_from_distance(hyper, dual_quaternion.distance(x1, x2))


@jax.jit
def gram(hyper: GPHyper, X1, X2=None) -> jnp.ndarray:
    """Kernel matrix ``[k(X1_i, X2_j)]``, DQ-CMP eq. 16; ``X1 (N, 8)``, ``X2 (P, 8)`` -> ``(N, P)``.

    With ``X2=None`` the Gram matrix of ``X1`` is returned, symmetrised and with its exact diagonal
    ``sigma_f^2`` (``d(x, x) = 0``), so it is positive semi-definite up to round-off.
    """
    X1 = trailing("X1", X1, (8,))
    sym = X2 is None
    X2 = X1 if sym else trailing("X2", X2, (8,))
    K = kernel(hyper, X1[..., :, None, :], X2[..., None, :, :])
    if sym:
        n = K.shape[-1]
        K = 0.5 * (K + jnp.swapaxes(K, -1, -2))
        K = jnp.where(jnp.eye(n, dtype=bool), hyper.signal_var, K)
    return K


@struct.dataclass
class GPPosterior:
    """Conditioned GP: training poses, Cholesky factor of ``K + sigma_n^2 I`` and ``alpha = (K + sigma_n^2 I)^{-1} Y``.

    Attributes:
      hyper: :class:`GPHyper`.  X: ``(N, 8)``.  chol: lower factor ``(N, N)``.  alpha: ``(N, D)``.
      jitter: the spectral shift ``j`` added to the noise variance (see the module docstring).
    """

    hyper: GPHyper
    X: jnp.ndarray
    chol: jnp.ndarray
    alpha: jnp.ndarray
    jitter: jnp.ndarray


def _targets(Y, n):
    Y = jnp.asarray(Y)
    Y = Y[:, None] if Y.ndim == 1 else Y.reshape(Y.shape[0], -1)
    if Y.shape[0] != n:
        raise ValueError(f"Y must have N={n} rows (one per training pose), got {Y.shape}")
    return Y


def jitter(hyper: GPHyper, K) -> jnp.ndarray:
    """Spectral shift ``max(0, -lambda_min(K)) (1 + 1e-6) + 1e-9 sigma_f^2`` that makes ``K + j I``
    positive definite (module docstring); no gradient flows through it."""
    lam = jnp.linalg.eigvalsh(jax.lax.stop_gradient(K))[..., 0]
    return jax.lax.stop_gradient(jnp.maximum(0.0, -lam) * (1 + 1e-6) + 1e-9 * hyper.signal_var)


@jax.jit
def _condition(hyper: GPHyper, X, Y) -> GPPosterior:
    X = trailing("X", X, (8,))
    Y = _targets(Y, X.shape[0])
    K = gram(hyper, X)
    j = jitter(hyper, K)
    A = K + (hyper.noise_var + j) * jnp.eye(X.shape[0], dtype=X.dtype)
    L = jnp.linalg.cholesky(A)
    alpha = jax.scipy.linalg.cho_solve((L, True), Y.astype(L.dtype))
    return GPPosterior(hyper=hyper, X=X, chol=L, alpha=alpha, jitter=j)


def check_poses(X, name: str = "X", tol: float = 1e-4) -> None:
    """``ValueError`` naming the first pose of ``X (N, 8)`` that is not a finite unit dual quaternion
    (``|r| = 1`` and ``r . d = 0``, DQ-CMP eq. 2). Checks concrete arrays on the host; under a
    trace (``jit``, ``vmap``) it checks only the shape."""
    if isinstance(X, jax.core.Tracer):
        trailing(name, X, (8,))
        return
    X = np.asarray(X, np.float64)
    if X.ndim != 2 or X.shape[-1] != 8 or X.shape[0] < 1:
        raise ValueError(f"{name} must have shape (N >= 1, 8), got {X.shape}")
    r, d = X[:, :4], X[:, 4:]
    bad = ~np.isfinite(X).all(1) | (np.abs(np.linalg.norm(r, axis=1) - 1) > tol) | (np.abs(np.sum(r * d, 1)) > tol)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"{name}[{i}] is not a unit dual quaternion (|r| = {np.linalg.norm(r[i]):.6g}, "
                         f"r.d = {np.sum(r[i] * d[i]):.3g}); normalise it with dual_quaternion.normalize")


def condition(hyper: GPHyper, X, Y) -> GPPosterior:
    """Condition the zero-mean GP on poses ``X (N, 8)`` and targets ``Y (N,)`` or ``(N, ...)``
    (flattened to ``(N, D)``), DQ-CMP eqs. 15-16, with the jitter rule of the module docstring.

    Raises:
      ValueError: a pose is not a finite unit dual quaternion, a shape is wrong, or ``Y`` is not finite.
    """
    check_poses(X)
    if not isinstance(Y, jax.core.Tracer) and not bool(jnp.all(jnp.isfinite(jnp.asarray(Y)))):
        raise ValueError("Y (the GP targets) holds NaN or inf")
    return _condition(hyper, X, Y)


@functools.partial(jax.jit, static_argnames="include_noise")
@full_precision
def predict(post: GPPosterior, Xq, include_noise: bool = False):
    """Predictive mean and variance at query poses ``Xq (..., 8)``, DQ-CMP eq. 15.

    ``mean = k* (K + sigma_n^2 I)^{-1} Y`` for every output; ``var = k** - k* (K + sigma_n^2 I)^{-1} k*^T``
    (shared by all outputs; ``+ sigma_n^2`` with ``include_noise``), clipped at 0.

    Returns:
      ``mean (..., D)``, ``var (...)``.
    """
    Xq = trailing("Xq", Xq, (8,))
    batch = Xq.shape[:-1]
    flat = Xq.reshape(-1, 8)
    ks = kernel(post.hyper, flat[:, None, :], post.X[None, :, :])              # (Q, N)
    mean = ks @ post.alpha
    v = jax.scipy.linalg.solve_triangular(post.chol, ks.T, lower=True)          # (N, Q)
    var = jnp.maximum(post.hyper.signal_var - jnp.sum(v * v, axis=0), 0.0)
    if include_noise:
        var = var + post.hyper.noise_var
    return mean.reshape(batch + mean.shape[-1:]), var.reshape(batch)


@jax.jit
def log_marginal_likelihood(hyper: GPHyper, X, Y) -> jnp.ndarray:
    """``sum_d log p(Y[:, d] | X)`` of the zero-mean GP with shared hyperparameters (scalar, nats)."""
    post = _condition(hyper, X, Y)
    Y = _targets(Y, post.X.shape[0]).astype(post.chol.dtype)
    n, D = Y.shape
    data_fit = -0.5 * jnp.sum(Y * post.alpha)
    log_det = -D * jnp.sum(jnp.log(jnp.diagonal(post.chol)))
    return data_fit + log_det - 0.5 * n * D * jnp.log(2.0 * jnp.pi)


def fit_hyper(X, Y, init: GPHyper | None = None, steps: int = 200, learning_rate: float = 0.05,
              min_noise_var: float = 1e-8) -> tuple[GPHyper, jnp.ndarray]:
    """Maximise the log marginal likelihood over the log-hyperparameters with Adam (optax).

    The loop is a jitted ``lax.scan``. ``log_noise_var`` is floored at ``ln(min_noise_var)`` so the
    Cholesky factor stays defined.

    Returns:
      ``(hyper, lml (steps,))`` with the objective before each step.
    """
    check_poses(X)
    X = trailing("X", X, (8,))
    Y = _targets(Y, X.shape[0])
    init = make_hyper(dtype=X.dtype) if init is None else init
    opt = optax.adam(learning_rate)
    floor = jnp.log(jnp.asarray(min_noise_var, X.dtype))

    def body(carry, _):
        h, s = carry
        lml, g = jax.value_and_grad(log_marginal_likelihood)(h, X, Y)
        upd, s = opt.update(jax.tree_util.tree_map(jnp.negative, g), s, h)
        h = optax.apply_updates(h, upd)
        h = h.replace(log_noise_var=jnp.maximum(h.log_noise_var, floor))
        return (h, s), lml

    @jax.jit
    def run(h):
        (h, _), lml = jax.lax.scan(body, (h, opt.init(h)), None, length=steps)
        return h, lml

    return run(init)


@full_precision
def reconstruct_wrench(weights, s, rbf: basis.RBF) -> jnp.ndarray:
    """Wrench profile from (predicted) weights, DQ-CMP eq. 17: ``f(s) = sum_i psi_i(s) w_i / sum_i psi_i(s)``.

    Args:
      weights: ``(..., 6, N_basis)`` wrench-primitive weights (N, Nm), DoF-major as in
        :mod:`cmpjax.primitives.wrench_primitive` (any number of wrench channels in place of 6).
      s: phase ``(T,)`` (or any shape ``S``).
      rbf: the basis layout of the primitive.

    Returns:
      ``(..., *S, 6)`` wrench.
    """
    weights = jnp.asarray(weights)
    weights = trailing("weights", weights, (weights.shape[-2] if weights.ndim >= 2 else 6, rbf.n_basis))
    psi = basis.normalized(s, rbf)                                               # (*S, N)
    return jnp.einsum("...wn,tn->...tw", weights, psi.reshape(-1, rbf.n_basis)).reshape(
        weights.shape[:-2] + jnp.shape(s) + weights.shape[-2:-1])


def predict_wrench(post: GPPosterior, x0, s, rbf: basis.RBF, n_wrench: int = 6):
    """GP-predicted wrench-primitive weights at start pose ``x0 (..., 8)`` and their profile (eqs. 15, 17).

    The posterior's outputs must be the DoF-major flattened ``(n_wrench, N_basis)`` weights
    (``wrench_primitive.flatten_weights``).

    Returns:
      ``(weights (..., n_wrench, N_basis), wrench (..., *S, n_wrench), var (...))``.
    """
    mean, var = predict(post, x0)
    if mean.shape[-1] != rbf.n_basis * n_wrench:
        raise ValueError(f"posterior has {mean.shape[-1]} outputs, need N_basis*n_wrench={rbf.n_basis * n_wrench}")
    w = mean.reshape(mean.shape[:-1] + (n_wrench, rbf.n_basis))
    return w, reconstruct_wrench(w, s, rbf), var
