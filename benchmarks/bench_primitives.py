"""Benchmark: geometric GIP decode throughput, the SPD exponential, the Euclidean ProDMP decode and
the ProDMP fit, JAX vs same-run baselines.

Prints ONE JSON object. ``--quick`` runs a small CPU-sized grid (a few minutes on 2 busy cores).

* GIP decode: JAX, the same JAX decode with the SPD exponential as it was before issue 34
  (``legacy_spd.py``: Jacobi ``eigh3`` per sample and step), and a straightforward vectorised NumPy
  implementation (same quadrature basis, closed-form exp maps, batched ``np.linalg.eigh`` for the SPD
  exponential) whose output is checked against JAX.
* SPD exponential alone (``spd.expm``, ``spd.exp_at`` with one base per horizon) against the legacy
  one, with the error of both against a float64 LAPACK ``eigh`` reference.
* Euclidean ProDMP decode (15 DoFs, the GIP's channel count) against NumPy and, where ``torch`` and
  ``mp_pytorch`` import, MP_PyTorch's ProDMP (``get_traj_pos``). Peers (NumPy/BLAS, torch) are
  timed at one thread and at their default thread count and the faster is kept (``timing.peer_threads``).

    python benchmarks/bench_primitives.py --quick
    python benchmarks/bench_primitives.py            # full grid: batches 1..65536, T 16..64
"""
from __future__ import annotations

import argparse
import contextlib
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from cmpjax.geometry import spd
from cmpjax.primitives import basis as rbf_basis
from cmpjax.primitives import gip, prodmp

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import legacy_spd  # noqa: E402
from timing import peer_threads  # noqa: E402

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


@contextlib.contextmanager
def _spd_exp_at(fn):
    """Trace with ``spd.exp_at`` replaced by ``fn`` (None: unchanged)."""
    orig = spd.exp_at
    if fn is not None:
        spd.exp_at = fn
    try:
        yield
    finally:
        spd.exp_at = orig


def make_jax_decode(cfg: gip.GIPConfig, legacy: bool = False):
    """Jitted, vmapped GIP decode; ``legacy`` traces it with the pre-issue-34 SPD exponential."""
    @jax.jit
    def dec(theta, p0, pd0, q0, om0, K0, Kd0, n0, nd0, times):
        def one(th, p, pd, q, om, K, Kd, n, nd):
            b = gip.GIPBoundary(t=jnp.zeros((), p.dtype), p=p, pdot=pd, q=q, omega=om, K=K, Kdot=Kd, n=n, ndot=nd)
            tr = gip.decode(gip.GIPParams.unstack(th), b, times, cfg)
            return tr.p, tr.q, tr.K, tr.n
        with _spd_exp_at(legacy_spd.exp_at if legacy else None):
            return jax.vmap(one)(theta, p0, pd0, q0, om0, K0, Kd0, n0, nd0)
    return dec


# ----------------------------------------------------------------------------- SPD exponential alone
def _eigh_expm64(S):
    w, V = np.linalg.eigh(np.asarray(S, np.float64))
    return (V * np.exp(w)[..., None, :]) @ np.swapaxes(V, -1, -2)


def bench_spd(B, T, reps, seed=0):
    """``expm`` on ``B*T`` whitened GIP-like tangents and ``exp_at`` with one base per horizon."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(B, 3, 3))
    K0 = (A @ np.swapaxes(A, 1, 2) * 50 + 300 * np.eye(3)).astype(np.float32)
    U = rng.normal(size=(B, T, 3, 3)) * 50
    U = (U + np.swapaxes(U, -1, -2)).astype(np.float32)                 # N/m, as the decode's Mandel tangents
    S = rng.normal(size=(B * T, 3, 3))
    S = (0.5 * (S + np.swapaxes(S, -1, -2))).astype(np.float32)        # dimensionless, norm ~2
    jS, jK, jU = jnp.asarray(S), jnp.asarray(K0), jnp.asarray(U)
    fns = {"expm": (jax.jit(spd.expm), jax.jit(legacy_spd.expm), (jS,)),
           "exp_at": (jax.jit(lambda K, U: spd.exp_at(K[:, None], U)),
                      jax.jit(lambda K, U: legacy_spd.exp_at(K[:, None], U)), (jK, jU))}
    rows = []
    ref_expm = _eigh_expm64(S[:4096])
    for name, (new, old, args) in fns.items():
        t_new, out_new = timeit(lambda: new(*args), reps)
        t_old, out_old = timeit(lambda: old(*args), reps)
        row = dict(fn=name, matrices=B * T, batch=B, steps=T, new_s=t_new, legacy_s=t_old, speedup=t_old / t_new,
                   new_ns_per_matrix=1e9 * t_new / (B * T), legacy_ns_per_matrix=1e9 * t_old / (B * T))
        if name == "expm":
            for tag, out in (("new", out_new), ("legacy", out_old)):
                d = np.asarray(out[:4096], np.float64) - ref_expm
                row[f"{tag}_max_rel_err_f32"] = float(np.max(np.linalg.norm(d, axis=(-2, -1))
                                                             / np.linalg.norm(ref_expm, axis=(-2, -1))))
        rows.append(row)
    return rows


# ----------------------------------------------------------------------------- Euclidean ProDMP decode
def make_mp_pytorch_prodmp(cfg: prodmp.ProDMPConfig, D):
    """MP_PyTorch's ProDMP with our config, or the reason it cannot run here."""
    try:
        import torch  # noqa: F401
        from mp_pytorch.mp import MPFactory
    except ImportError as e:
        return None, f"not installed ({e.name})"
    conf = dict(num_dof=D, tau=cfg.tau, learn_tau=False, learn_delay=False, mp_type="prodmp",
                mp_args=dict(num_basis=cfg.n_basis, basis_bandwidth_factor=2, num_basis_outside=0,
                             alpha=cfg.alpha, alpha_phase=cfg.alpha_phase, dt=0.01))
    return MPFactory.init_mp(**conf), None


def bench_prodmp_decode(cfg: prodmp.ProDMPConfig, batches, horizons, reps, D=15):
    mp, why = make_mp_pytorch_prodmp(cfg, D)
    N = cfg.n_basis + 1
    dec = jax.jit(lambda th, yb, ydb, t: prodmp.decode_with_basis(prodmp.basis(cfg, t), th, yb, ydb)[0])
    rows = []
    for T in horizons:
        times_np = np.linspace(0, TAU, T)
        for B in batches:
            rng = np.random.default_rng(2)
            th = rng.normal(size=(B, D, N)).astype(np.float32)
            yb, ydb = (rng.normal(size=(B, D)).astype(np.float32) for _ in range(2))
            jin = tuple(jnp.asarray(a) for a in (th, yb, ydb))
            t_jax, y = timeit(lambda: dec(*jin, jnp.asarray(times_np, jnp.float32)), reps)
            xi1, xi2, H = np_basis(cfg, times_np)
            np_dec = lambda: (xi1[None, :, None] * yb[:, None] + xi2[None, :, None] * ydb[:, None]  # noqa: E731
                              + np.einsum("tn,bdn->btd", H, th))
            pn = peer_threads(np_dec, "blas", reps=max(1, reps // 3))
            row = dict(batch=B, steps=T, dofs=D, jax_s=t_jax, jax_states_per_s=B * T / t_jax, numpy_s=pn["s"],
                       numpy_threads=pn["threads"], numpy_s_1thread=pn["s_1thread"], numpy_s_default=pn["s_default"],
                       speedup_vs_numpy=pn["s"] / t_jax,
                       max_abs_diff_vs_numpy=float(np.max(np.abs(np.asarray(y, np.float64) - np_dec()))))
            if mp is None:
                row["mp_pytorch"] = why
            else:
                import torch
                tt = torch.as_tensor(times_np, dtype=torch.float32).expand(B, T)
                params = torch.as_tensor(th.reshape(B, D * N))
                kw = dict(times=tt, params=params, init_time=tt[:, 0], init_pos=torch.as_tensor(yb),
                          init_vel=torch.as_tensor(ydb))
                with torch.no_grad():
                    pt = peer_threads(lambda: mp.get_traj_pos(**kw), "torch", reps=max(1, reps // 3))
                    # same ODE check: with zero weights and goal only the boundary terms remain
                    zero = mp.get_traj_pos(**dict(kw, params=torch.zeros_like(params))).numpy()
                zero_jax = np.asarray(dec(jnp.zeros_like(jin[0]), *jin[1:], jnp.asarray(times_np, jnp.float32)))
                row.update(mp_pytorch_s=pt["s"], mp_pytorch_threads=pt["threads"],
                           max_abs_diff_boundary_response_vs_mp_pytorch=float(np.max(np.abs(zero - zero_jax))),
                           mp_pytorch_s_1thread=pt["s_1thread"], mp_pytorch_s_default=pt["s_default"],
                           speedup_vs_mp_pytorch=pt["s"] / t_jax)
            rows.append(row)
    return rows, why


def timeit(fn, reps, block=True):
    """``(best-of-reps wall seconds, output)`` after one warm-up call: the minimum is the time least
    disturbed by other processes on a shared machine (as ``timing.best_time``)."""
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
    return min(ts), out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="small CPU grid (< 1 min)")
    ap.add_argument("--n-basis", type=int, default=10)
    ap.add_argument("--numpy-max-states", type=int, default=None,
                    help="skip the NumPy baseline above this many decoded states (default 2^18 quick, 2^22 full)")
    args = ap.parse_args()
    batches = [1, 64, 1024, 4096] if args.quick else [1, 16, 256, 4096, 65536]
    horizons = [16, 64]
    reps = 5 if args.quick else 10
    np_max = args.numpy_max_states or (2 ** 18 if args.quick else 2 ** 22)
    cfg = gip.GIPConfig(prodmp.ProDMPConfig(n_basis=args.n_basis, alpha=25.0, tau=TAU))
    dec = make_jax_decode(cfg)
    dec_legacy = make_jax_decode(cfg, legacy=True)
    dev = jax.devices()[0]
    results = []
    for T in horizons:
        times_np = np.linspace(0, TAU, T)
        times = jnp.asarray(times_np, jnp.float32)
        for B in batches:
            inp = make_inputs(B, cfg)
            jin = tuple(jax.device_put(jnp.asarray(a), dev) for a in inp)
            t_jax, out = timeit(lambda: dec(*jin, times), reps)
            t_leg, out_leg = timeit(lambda: dec_legacy(*jin, times), max(1, reps // 3))
            row = dict(batch=B, steps=T, jax_s=t_jax, jax_horizons_per_s=B / t_jax, jax_states_per_s=B * T / t_jax,
                       jax_legacy_spd_s=t_leg, speedup_vs_legacy_spd=t_leg / t_jax,
                       max_rel_diff_K_vs_legacy=float(np.max(np.abs(np.asarray(out[2]) - np.asarray(out_leg[2]))
                                                             / (1 + np.abs(np.asarray(out_leg[2]))))))
            if B * T <= np_max:
                inp64 = tuple(a.astype(np.float64) for a in inp)
                pn = peer_threads(lambda: np_decode(cfg.prodmp, *inp64, times_np), "blas", reps=max(1, reps // 3))
                t_np, out_np = pn["s"], np_decode(cfg.prodmp, *inp64, times_np)
                err = max(float(np.max(np.abs(np.asarray(a, np.float64) - b) / (1 + np.abs(b)))) for a, b in zip(out, out_np))
                errK = {tag: float(np.max(np.abs(np.asarray(o[2], np.float64) - out_np[2]) / (1 + np.abs(out_np[2]))))
                        for tag, o in (("jax", out), ("legacy", out_leg))}
                row.update(numpy_s=t_np, numpy_threads=pn["threads"], numpy_s_1thread=pn["s_1thread"],
                           numpy_s_default=pn["s_default"], numpy_states_per_s=B * T / t_np,
                           speedup_vs_numpy=t_np / t_jax, max_rel_diff_vs_numpy=err,
                           max_rel_diff_K_vs_numpy=errK["jax"], max_rel_diff_K_legacy_vs_numpy=errK["legacy"])
            results.append(row)

    spd_rows = [r for T in horizons for r in bench_spd(4096, T, reps)]
    pd_rows, mp_why = bench_prodmp_decode(cfg.prodmp, batches, horizons, reps)
    pd_by = {(r["batch"], r["steps"]): r for r in pd_rows}
    for r in results:  # GIP decode (15 channels + manifold maps) against the 15-DoF Euclidean decode
        e = pd_by.get((r["batch"], r["steps"]))
        if e:
            r["gip_over_prodmp_jax_time"] = r["jax_s"] / e["jax_s"]
            if "mp_pytorch_s" in e:
                r["speedup_vs_mp_pytorch_prodmp"] = e["mp_pytorch_s"] / r["jax_s"]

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
        pn = peer_threads(np_fit, "blas", reps=max(1, reps // 3))
        t_np, th_np = pn["s"], np_fit()
        fit_rows.append(dict(batch=B, steps=T, dofs=D, jax_s=t_jax, jax_fits_per_s=B / t_jax, numpy_s=t_np,
                             numpy_threads=pn["threads"], numpy_fits_per_s=B / t_np, speedup_vs_numpy=t_np / t_jax,
                             max_abs_diff_vs_numpy=float(np.max(np.abs(np.asarray(th) - th_np)))))

    print(json.dumps(dict(
        benchmark="primitives", device=dev.device_kind, platform=dev.platform, backend=jax.default_backend(),
        jax_version=jax.__version__, dtype="float32 (JAX) / float64 (NumPy)", quick=args.quick,
        config=dict(n_basis=cfg.prodmp.n_basis, alpha=cfg.prodmp.alpha, alpha_phase=cfg.prodmp.alpha_phase,
                    tau=cfg.prodmp.tau, n_quadrature=(cfg.prodmp.n_basis + 2) * cfg.prodmp.n_nodes),
        baseline="straightforward NumPy decode (same basis, eigh SPD exp), same run; legacy = pre-issue-34 "
                 "Jacobi eigh3 SPD exponential (benchmarks/legacy_spd.py), same run",
        threads=dict(cpu_count=os.cpu_count(), note="peers: faster of 1 thread and default (timing.peer_threads)"),
        mp_pytorch=mp_why or "timed", gip_decode=results, spd_exp=spd_rows, prodmp_decode=pd_rows,
        prodmp_fit=fit_rows), indent=None))


if __name__ == "__main__":
    main()
