"""The SPD exponential as it was before issue 34 (commit a99a7b5, ``cmpjax/geometry/spd.py``), kept
only so that ``bench_primitives.py`` can time it beside the current one in the same process.

A 5-sweep cyclic Jacobi ``eigh3`` (each rotation a 3x3 matrix built with ``.at[].set`` and applied
with batched matmuls) per matrix, then ``V e^L V^T``; ``exp_at`` by ``B^(1/2) expm(B^(-1/2) U
B^(-1/2)) B^(1/2)`` with two more Jacobi decompositions of the base. Primal values only.
"""
import jax
import jax.numpy as jnp


def _t(S):
    return jnp.swapaxes(S, -1, -2)


def eigh3(S, sweeps=5):
    A = S
    V = jnp.broadcast_to(jnp.eye(3, dtype=S.dtype), S.shape)
    tiny = jnp.finfo(S.dtype).tiny
    for _ in range(sweeps):
        for p, q in ((0, 1), (0, 2), (1, 2)):
            apq, app, aqq = A[..., p, q], A[..., p, p], A[..., q, q]
            skip = jnp.abs(apq) <= tiny
            theta = (aqq - app) / (2.0 * jnp.where(skip, 1.0, apq))
            t = jnp.sign(theta) / (jnp.abs(theta) + jnp.sqrt(theta * theta + 1.0))
            t = jnp.where(skip, 0.0, jnp.where(theta == 0, 1.0, t))
            c = 1.0 / jnp.sqrt(t * t + 1.0)
            sn = t * c
            J = jnp.broadcast_to(jnp.eye(3, dtype=S.dtype), S.shape)
            J = J.at[..., p, p].set(c).at[..., q, q].set(c).at[..., p, q].set(sn).at[..., q, p].set(-sn)
            A = _t(J) @ A @ J
            V = V @ J
    w = jnp.diagonal(A, axis1=-2, axis2=-1)
    order = jnp.argsort(w, axis=-1)
    return jnp.take_along_axis(w, order, -1), jnp.take_along_axis(V, order[..., None, :], -1)


def _spectral(f):
    def fn(S):
        w, V = eigh3(S)
        return (V * f(w)[..., None, :]) @ _t(V)
    return fn


_sqrtm = _spectral(jnp.sqrt)
_inv_sqrtm = _spectral(jax.lax.rsqrt)
_expm = _spectral(jnp.exp)


def _sym(S):
    return 0.5 * (S + _t(S))


def _congruence(A, X):
    Y = A @ X @ A
    return 0.5 * (Y + _t(Y))


def expm(S):
    return _expm(_sym(S))


def exp_at(base, U):
    B, U = _sym(base), _sym(U)
    return _congruence(_sqrtm(B), _expm(_congruence(_inv_sqrtm(B), U)))
