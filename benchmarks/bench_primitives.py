"""Benchmark: geometric GIP decode throughput and ProDMP fit speed, JAX vs a same-run NumPy baseline.

Prints ONE JSON object. ``--quick`` runs a small CPU-sized grid (< 1 min). The NumPy baseline is a
straightforward vectorised implementation of the same decode (same quadrature basis, closed-form
exp maps, batched ``np.linalg.eigh`` for the SPD exponential); its output is checked against JAX.

    python benchmarks/bench_primitives.py --quick
    python benchmarks/bench_primitives.py            # full grid: batches 1..65536, T 16..64
"""
from __future__ import annotations

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from cmpjax.primitives import basis as rbf_basis
from cmpjax.primitives import gip, prodmp

TAU = 1.6


# ----------------------------------------------------------------------------- NumPy baseline
def np_basis(cfg: prodmp.ProDMPConfig, times, t_b=0.0):
    """Same closed form and quadrature as cmpjax.primitives.prodmp.basis, in NumPy."""
    a, tau = cfg.alpha / 2, cfg.tau
    u, ub = times / tau, t_b / tau
    d = u - ub
    xi1 = np.exp(-a * d) * (1 + a * d)
    xi2 = tau * d * np.exp(-a * d)
    n_pan = cfg.n_panels or cfg.n_basis + 2
    x, w = np.polynomial.legendre.leggauss(cfg.n_nodes)
    frac = ((np.arange(n_pan)[:, None] + (1 + x) / 2) / n_pan).ravel()
    wq = np.tile(w / (2 * n_pan), n_pan)
    v = ub + d[:, None] * frac
    lag = u[:, None] - v
    c, h = rbf_basis.centres_widths(cfg.rbf)
    s = np.exp(-cfg.alpha_phase * v)
    lp = -h * (s[..., None] - c) ** 2
    psi = np.exp(lp - lp.max(-1, keepdims=True))
    f = cfg.alpha ** 2 / 4 * s[..., None] * psi / psi.sum(-1, keepdims=True)
    Hw = np.einsum("tq,tqn->tn", d[:, None] * wq * lag * np.exp(-a * lag), f)
    return xi1, xi2, np.concatenate([Hw, (1 - xi1)[:, None]], -1)


def np_quat_exp_at(q0, r):
    ang = np.linalg.norm(r, axis=-1, keepdims=True)
    sinc = np.where(ang > 1e-8, np.sin(ang / 2) / np.maximum(ang, 1e-12), 0.5)
    e = np.concatenate([np.cos(ang / 2), sinc * r], -1)
    w1, v1 = e[..., :1], e[..., 1:]
    w2, v2 = q0[..., :1], q0[..., 1:]
    return np.concatenate([w1 * w2 - np.sum(v1 * v2, -1, keepdims=True),
                           w1 * v2 + w2 * v1 + np.cross(v1, v2)], -1)


def np_from_mandel(z):
    s = 1 / np.sqrt(2)
    a, b, c, d, e, f = (z[..., i] for i in range(6))
    return np.stack([np.stack([a, f * s, e * s], -1), np.stack([f * s, b, d * s], -1),
                     np.stack([e * s, d * s, c], -1)], -2)


def np_decode(cfg, theta, p0, pd0, q0, om0, K0, Kd0, n0, nd0, times):
    """theta (B, 15, N+1), boundary arrays (B, ...), times (T,) -> p, q, K, n."""
    xi1, xi2, H = np_basis(cfg, times)
    tn = theta[:, 12:]
    tn = tn - n0[:, :, None] * np.sum(n0[:, :, None] * tn, 1, keepdims=True)
    theta = np.concatenate([theta[:, :12], tn], 1)
    r2 = 1 / np.sqrt(2)
    kd = np.stack([Kd0[:, 0, 0], Kd0[:, 1, 1], Kd0[:, 2, 2], Kd0[:, 1, 2] / r2, Kd0[:, 0, 2] / r2, Kd0[:, 0, 1] / r2], -1)
    ndp = nd0 - n0 * np.sum(n0 * nd0, -1, keepdims=True)
    Xb = np.concatenate([p0, np.zeros((p0.shape[0], 12))], -1)
    Xdb = np.concatenate([pd0, om0, kd, ndp], -1)
    X = xi1[None, :, None] * Xb[:, None] + xi2[None, :, None] * Xdb[:, None] + np.einsum("tn,bdn->btd", H, theta)
    p = X[..., :3]
    q = np_quat_exp_at(q0[:, None], X[..., 3:6])
    L, V = np.linalg.eigh(K0)
    Kh = (V * np.sqrt(L)[:, None]) @ np.swapaxes(V, 1, 2)
    Kih = (V / np.sqrt(L)[:, None]) @ np.swapaxes(V, 1, 2)
    S = Kih[:, None] @ np_from_mandel(X[..., 6:12]) @ Kih[:, None]
    l2, V2 = np.linalg.eigh(S)
    K = Kh[:, None] @ ((V2 * np.exp(l2)[..., None, :]) @ np.swapaxes(V2, -1, -2)) @ Kh[:, None]
    u = X[..., 12:]
    a = np.linalg.norm(u, axis=-1, keepdims=True)
    n = np.cos(a) * n0[:, None] + np.where(a > 1e-12, np.sin(a) / np.maximum(a, 1e-12), 1.0) * u
    return p, q, K, n


# ----------------------------------------------------------------------------- inputs
def make_inputs(B, cfg: gip.GIPConfig, seed=0):
    rng = np.random.default_rng(seed)
    N = cfg.n_params
    theta = np.concatenate([rng.normal(size=(B, 3, N)) * 0.1, rng.normal(size=(B, 3, N)) * 0.3,
                            rng.normal(size=(B, 6, N)) * 50, rng.normal(size=(B, 3, N)) * 0.2], 1)
    q0 = rng.normal(size=(B, 4)); q0 /= np.linalg.norm(q0, axis=-1, keepdims=True)
    A = rng.normal(size=(B, 3, 3))
    K0 = A @ np.swapaxes(A, 1, 2) * 50 + 300 * np.eye(3)
    n0 = rng.normal(size=(B, 3)); n0 /= np.linalg.norm(n0, axis=-1, keepdims=True)
    Kd = rng.normal(size=(B, 3, 3)); Kd = Kd + np.swapaxes(Kd, 1, 2)
    args = (theta, rng.normal(size=(B, 3)), rng.normal(size=(B, 3)) * 0.1, q0, rng.normal(size=(B, 3)) * 0.2,
            K0, Kd, n0, rng.normal(size=(B, 3)) * 0.1)
    return tuple(a.astype(np.float32) for a in args)


def make_jax_decode(cfg: gip.GIPConfig):
    @jax.jit
    def dec(theta, p0, pd0, q0, om0, K0, Kd0, n0, nd0, times):
        def one(th, p, pd, q, om, K, Kd, n, nd):
            b = gip.GIPBoundary(t=jnp.zeros((), p.dtype), p=p, pdot=pd, q=q, omega=om, K=K, Kdot=Kd, n=n, ndot=nd)
            tr = gip.decode(gip.GIPParams.unstack(th), b, times, cfg)
            return tr.p, tr.q, tr.K, tr.n
        return jax.vmap(one)(theta, p0, pd0, q0, om0, K0, Kd0, n0, nd0)
    return dec


def timeit(fn, reps, block=True):
    out = fn()
    if block:
        jax.block_until_ready(out)
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fn()
        if block:
            jax.block_until_ready(out)
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts), out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="small CPU grid (< 1 min)")
    ap.add_argument("--n-basis", type=int, default=10)
    ap.add_argument("--numpy-max-states", type=int, default=None,
                    help="skip the NumPy baseline above this many decoded states (default 2^18 quick, 2^22 full)")
    args = ap.parse_args()
    batches = [1, 64, 1024] if args.quick else [1, 16, 256, 4096, 65536]
    horizons = [16, 64]
    reps = 3 if args.quick else 10
    np_max = args.numpy_max_states or (2 ** 18 if args.quick else 2 ** 22)
    cfg = gip.GIPConfig(prodmp.ProDMPConfig(n_basis=args.n_basis, alpha=25.0, tau=TAU))
    dec = make_jax_decode(cfg)
    dev = jax.devices()[0]
    results = []
    for T in horizons:
        times_np = np.linspace(0, TAU, T)
        times = jnp.asarray(times_np, jnp.float32)
        for B in batches:
            inp = make_inputs(B, cfg)
            jin = tuple(jax.device_put(jnp.asarray(a), dev) for a in inp)
            t_jax, out = timeit(lambda: dec(*jin, times), reps)
            row = dict(batch=B, steps=T, jax_s=t_jax, jax_horizons_per_s=B / t_jax, jax_states_per_s=B * T / t_jax)
            if B * T <= np_max:
                inp64 = tuple(a.astype(np.float64) for a in inp)
                t_np, out_np = timeit(lambda: np_decode(cfg.prodmp, *inp64, times_np), max(1, reps // 3), block=False)
                err = max(float(np.max(np.abs(np.asarray(a, np.float64) - b) / (1 + np.abs(b)))) for a, b in zip(out, out_np))
                row.update(numpy_s=t_np, numpy_states_per_s=B * T / t_np, speedup_vs_numpy=t_np / t_jax,
                           max_rel_diff_vs_numpy=err)
            results.append(row)

    # ProDMP least-squares fit: B trajectories of T samples x D DoFs, shared times
    pcfg = cfg.prodmp
    fit_rows = []
    for B in ([1, 256] if args.quick else [1, 256, 16384]):
        T, D = 64, 15
        times_np = np.linspace(0, TAU, T)
        rng = np.random.default_rng(1)
        y = np.cumsum(rng.normal(size=(B, T, D)), 1).astype(np.float32) * 0.01
        yb, ydb = y[:, 0], np.zeros((B, D), np.float32)
        fit = jax.jit(lambda y, yb, ydb, t: prodmp.fit(pcfg, y, t, yb, ydb))
        jy = tuple(jax.device_put(jnp.asarray(a), dev) for a in (y, yb, ydb))
        t_jax, th = timeit(lambda: fit(*jy, jnp.asarray(times_np, jnp.float32)), reps)

        def np_fit():
            xi1, xi2, H = np_basis(pcfg, times_np)
            tgt = y - xi1[None, :, None] * yb[:, None] - xi2[None, :, None] * ydb[:, None]
            sol = np.linalg.lstsq(H, tgt.transpose(1, 0, 2).reshape(T, -1), rcond=None)[0]
            return sol.reshape(-1, B, D).transpose(1, 2, 0)
        t_np, th_np = timeit(np_fit, max(1, reps // 3), block=False)
        fit_rows.append(dict(batch=B, steps=T, dofs=D, jax_s=t_jax, jax_fits_per_s=B / t_jax, numpy_s=t_np,
                             numpy_fits_per_s=B / t_np, speedup_vs_numpy=t_np / t_jax,
                             max_abs_diff_vs_numpy=float(np.max(np.abs(np.asarray(th) - th_np)))))

    print(json.dumps(dict(
        benchmark="primitives", device=dev.device_kind, platform=dev.platform, backend=jax.default_backend(),
        jax_version=jax.__version__, dtype="float32 (JAX) / float64 (NumPy)", quick=args.quick,
        config=dict(n_basis=cfg.prodmp.n_basis, alpha=cfg.prodmp.alpha, alpha_phase=cfg.prodmp.alpha_phase,
                    tau=cfg.prodmp.tau, n_quadrature=(cfg.prodmp.n_basis + 2) * cfg.prodmp.n_nodes),
        baseline="straightforward NumPy decode (same basis, eigh SPD exp), same run",
        gip_decode=results, prodmp_fit=fit_rows), indent=None))


if __name__ == "__main__":
    main()
