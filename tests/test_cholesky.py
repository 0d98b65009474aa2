"""Unrolled Cholesky / SPD solves against numpy and scipy, and the control tick free of LAPACK calls
(jaxlib's batched LAPACK kernels deadlock XLA's CPU thread pool at large batches on few cores)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from cmpjax.control import impedance as imp
from cmpjax.geometry import cholesky
from cmpjax.sim import sensing
from cmpjax.sim.tasks import get_task
from cmpjax.control.robot_state import RobotState


def _spd(rng, n, batch=(), cond=1e3):
    Q = np.linalg.qr(rng.normal(size=batch + (n, n)))[0]
    w = np.geomspace(1.0, cond, n) * rng.uniform(0.5, 2.0, size=batch + (n,))
    return (Q * w[..., None, :]) @ np.swapaxes(Q, -1, -2)


@pytest.mark.parametrize("n", [1, 3, 6, 7])
def test_cholesky_and_solves_match_numpy_scipy(n, x64):
    rng = np.random.default_rng(n)
    A = _spd(rng, n, (4,))
    B = rng.normal(size=(4, n, 5))
    L = np.asarray(cholesky.cholesky(jnp.asarray(A)))
    np.testing.assert_allclose(L, np.linalg.cholesky(A), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(cholesky.solve_lower(jnp.asarray(L), jnp.asarray(B))),
                               [scipy.linalg.solve_triangular(l, b, lower=True) for l, b in zip(L, B)], rtol=1e-9)
    np.testing.assert_allclose(np.asarray(cholesky.solve_lower_t(jnp.asarray(L), jnp.asarray(B))),
                               [scipy.linalg.solve_triangular(l.T, b, lower=False) for l, b in zip(L, B)], rtol=1e-9)
    np.testing.assert_allclose(np.asarray(cholesky.spd_solve(jnp.asarray(A), jnp.asarray(B))),
                               np.linalg.solve(A, B), rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(np.asarray(cholesky.spd_solve(jnp.asarray(A), jnp.asarray(B[..., 0]))),
                               np.linalg.solve(A, B[..., :1])[..., 0], rtol=1e-8, atol=1e-12)
    Ainv = np.asarray(cholesky.spd_inv(jnp.asarray(A)))
    np.testing.assert_allclose(Ainv @ A, np.broadcast_to(np.eye(n), A.shape), atol=1e-9)


def test_not_positive_definite_gives_nan():
    A = jnp.diag(jnp.array([1.0, -1.0, 2.0]))
    assert np.all(np.isnan(np.asarray(cholesky.spd_solve(A, jnp.ones(3)))[1:]))


def test_control_tick_has_no_lapack_call():
    """Impedance torque + wrench estimate, vmapped over a batch, lower to elementwise code only."""
    n, B = 7, 1024
    rng = np.random.default_rng(0)
    st = RobotState(q=jnp.zeros((B, n)), qd=jnp.zeros((B, n)), tcp_pos=jnp.zeros((B, 3)),
                    tcp_quat=jnp.tile(jnp.array([1.0, 0, 0, 0]), (B, 1)), tcp_vel=jnp.zeros((B, 6)),
                    jac=jnp.asarray(rng.normal(size=(B, 6, n))), mass=jnp.asarray(_spd(rng, n, (B,), 10.0)),
                    bias=jnp.zeros((B, n)), tau_ext=jnp.asarray(rng.normal(size=(B, n))))
    ip = imp.impedance_params(get_task("boxflip_fr3").robot_info)
    ref = imp.impedance_ref(jnp.zeros(3), jnp.array([1.0, 0, 0, 0]), 500.0, 20.0)

    def tick(s):
        tau = jax.vmap(lambda x: imp.impedance_torque(ip, x, ref, x.bias))(s)
        return tau, jax.vmap(sensing.wrench_from_torque)(s.jac, s.tau_ext)

    text = jax.jit(tick).lower(st).as_text()
    assert "lapack" not in text.lower() and "custom_call" not in text
