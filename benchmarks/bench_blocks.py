"""Benchmark the DQ-CMP / energy-tank / CRP blocks; prints ONE JSON object on stdout.

* GP on SE(3) (cmpjax.learn.gp): predictive mean + variance throughput (queries/s) for 6..1000
  training poses, against scikit-learn's GaussianProcessRegressor given the same kernel as a
  precomputed matrix (so sklearn pays no distance evaluations; optimizer off).
* Energy tanks (cmpjax.control.energy_tank): tank-steps/s for 1..16384 parallel 6-DoF tanks in a
  jitted lax.scan, against a vectorised NumPy loop over time.
* CRP (cmpjax.learn.act, Table 2 sizes): deployment inference latency at batch 1 and 4096.

Usage: python benchmarks/bench_blocks.py [--quick] [--sections gp,energy_tank,crp_inference]
"""
from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
from timing import best_time, peer_threads


_time = best_time


def _random_poses(rng, n):
    from cmpjax.geometry import dual_quaternion, quaternion

    p = rng.normal(0, 0.3, (n, 3)).astype(np.float32)
    q = quaternion.exp(jnp.asarray(rng.normal(0, 0.8, (n, 3)), jnp.float32))
    return dual_quaternion.from_pose(jnp.asarray(p), q)


def bench_gp(sizes, n_query, n_out, reps):
    from sklearn.gaussian_process import GaussianProcessRegressor
    from sklearn.gaussian_process.kernels import Kernel

    from cmpjax.learn import gp

    class Precomputed(Kernel):
        """sklearn kernel reading a precomputed Gram matrix indexed by sample id (column 0 of X)."""

        def __init__(self, K_full=None):
            self.K_full = K_full

        def __call__(self, X, Y=None, eval_gradient=False):
            i = X[:, 0].astype(int)
            j = i if Y is None else Y[:, 0].astype(int)
            return self.K_full[np.ix_(i, j)]

        def diag(self, X):
            return np.diag(self.K_full)[X[:, 0].astype(int)]

        def is_stationary(self):
            return False

    rng = np.random.default_rng(0)
    hyper = gp.make_hyper(lengthscale=0.5, signal_var=1.0, noise_var=1e-3)
    predict = jax.jit(gp.predict)
    rows = []
    for n in sizes:
        X = _random_poses(rng, n + n_query)
        Xt, Xq = X[:n], X[n:]
        Y = jnp.asarray(rng.normal(size=(n, n_out)), jnp.float32)
        post = gp.condition(hyper, Xt, Y)
        t_ours = _time(lambda: predict(post, Xq), reps)
        with jax.enable_x64(True):  # float32 Gram matrices of ~1000 poses are not PD to potrf
            X64 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), X)
            h64 = jax.tree_util.tree_map(lambda a: jnp.asarray(a, jnp.float64), hyper)
            K_full = np.asarray(gp.gram(h64, X64), np.float64)
        skl = GaussianProcessRegressor(kernel=Precomputed(K_full), alpha=1e-3, optimizer=None, normalize_y=False)
        idx = np.arange(n + n_query, dtype=float)[:, None]
        min_eig = float(np.linalg.eigvalsh(K_full[:n, :n]).min())
        try:
            skl.fit(idx[:n], np.asarray(Y, np.float64))
        except np.linalg.LinAlgError:
            # The dual-quaternion RBF on the eq. 14 distance is not positive definite for every pose
            # set (min eigenvalue ~ -6e-3 for 1000 random poses): report it instead of a timing.
            rows.append({"n_train": n, "n_query": n_query, "error": "Gram matrix not positive definite",
                         "min_eig_gram": min_eig, "queries_per_s": n_query / t_ours})
            continue
        pt = peer_threads(lambda: skl.predict(idx[n:], return_std=True), "blas", reps=reps)
        t_skl = pt["s"]
        m_skl, s_skl = skl.predict(idx[n:], return_std=True)
        m, v = predict(post, Xq)
        err = float(np.max(np.abs(np.asarray(m) - m_skl)))
        rows.append({"n_train": n, "n_query": n_query, "n_outputs": n_out,
                     "queries_per_s": n_query / t_ours, "sklearn_queries_per_s": n_query / t_skl,
                     "speedup_vs_sklearn": t_skl / t_ours, "max_abs_mean_diff_vs_sklearn": err,
                     "sklearn_threads": pt["threads"], "sklearn_s_1thread": pt["s_1thread"],
                     "sklearn_s_default": pt["s_default"],
                     "min_eig_gram": min_eig})
    return rows


def _numpy_tank(E, xdot, F_e, sigma2, p):
    """Vectorised NumPy loop over time of the same tank update (baseline)."""
    Emax, Es = np.asarray(p.E_max), np.asarray(p.E_star)
    Pmin, Pmax = np.asarray(p.P_d_min), np.asarray(p.P_d_max)
    s_lo, s_hi = np.asarray(p.sigma2_min), np.asarray(p.sigma2_max)
    KP, Kmin, dt, floor = np.asarray(p.K_P), np.asarray(p.K_min), float(p.dt), float(p.dissipation_floor)
    for t in range(xdot.shape[0]):
        h = np.clip((E - Es) / (Emax - Es), 0, 1)
        P_in = xdot[t] * F_e[t]
        P_d = Pmin + (Pmax - Pmin) * np.clip((sigma2[t] - s_lo) / (s_hi - s_lo), 0, 1)
        E = np.clip(E + dt * (P_in - h * P_in - np.maximum(1 - h, floor) * P_d), 0, Emax)
        h = np.clip((E - Es) / (Emax - Es), 0, 1)
        K = KP * (1 - h) + Kmin * h
        trig = h >= 0.8
    return E, K, trig


def bench_tank(batches, T, reps):
    from cmpjax.control import energy_tank as et

    p = et.make_params(6, dt=1e-3)
    rng = np.random.default_rng(1)

    @jax.jit
    def run(E0, xdot, F_e, s2):
        def body(s, u):
            s, out = et.step(p, s, et.Inputs(xdot=u[0], F_e=u[1], sigma2=u[2]))
            return s, None
        s, _ = jax.lax.scan(body, et.State(E=E0), (xdot, F_e, s2))
        return s.E

    rows = []
    for B in batches:
        xdot = rng.normal(0, 0.1, (T, B, 6)).astype(np.float32)
        F_e = rng.normal(0, 10, (T, B, 6)).astype(np.float32)
        s2 = rng.uniform(0, 1, (T, B, 6)).astype(np.float32)
        args = [jnp.asarray(a) for a in (np.zeros((B, 6), np.float32), xdot, F_e, s2)]
        t_ours = _time(lambda: run(*args), reps)
        t0 = time.perf_counter()
        E_np, _, _ = _numpy_tank(np.zeros((B, 6), np.float32), xdot, F_e, s2, p)
        t_np = time.perf_counter() - t0
        err = float(np.max(np.abs(np.asarray(run(*args)) - E_np)))
        rows.append({"n_tanks": B, "n_steps": T, "tank_steps_per_s": B * T / t_ours,
                     "numpy_tank_steps_per_s": B * T / t_np, "speedup_vs_numpy": t_np / t_ours,
                     "max_abs_energy_diff_vs_numpy": err})
    return rows


def bench_crp(batches, reps):
    from cmpjax.learn import act

    cfg = act.ACTConfig(obs_dim=48, act_dim=16, current_dim=16)   # LEAP hand: 16 joints, Table 2 sizes
    params = act.init_params(cfg, jax.random.key(0))
    f = jax.jit(lambda p, o: act.predict(p, cfg, o))
    rows = []
    for B in batches:
        obs = jax.random.normal(jax.random.key(B), (B, cfg.H, cfg.obs_dim))
        t = _time(lambda: f(params, obs), reps)
        rows.append({"batch": B, "latency_ms": 1e3 * t, "samples_per_s": B / t})
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes for a < 1 min CPU run")
    ap.add_argument("--sections", default="gp,energy_tank,crp_inference",
                    help="comma list of gp, energy_tank, crp_inference (default: all)")
    args = ap.parse_args()
    if args.quick:
        gp_sizes, n_query, tank_batches, T, crp_batches, reps = [6, 100], 256, [1, 256, 16384], 200, [1, 256], 3
    else:
        gp_sizes, n_query, tank_batches, T, crp_batches, reps = ([6, 30, 100, 300, 1000], 1000,
                                                                 [1, 16, 256, 4096, 16384], 1000, [1, 4096], 10)
    dev = jax.devices()[0]
    out = {
        "benchmark": "bench_blocks",
        "device": getattr(dev, "device_kind", str(dev)),
        "platform": dev.platform,
        "backend": jax.default_backend(),
        "quick": args.quick,
        "baselines": {"gp": "sklearn GaussianProcessRegressor(optimizer=None) on a precomputed kernel matrix",
                      "energy_tank": "vectorised NumPy loop over time (same equations)"},
    }
    run = {"gp": lambda: bench_gp(gp_sizes, n_query, n_out=60, reps=reps),   # 10 basis x 6 wrench weights
           "energy_tank": lambda: bench_tank(tank_batches, T, reps),
           "crp_inference": lambda: bench_crp(crp_batches, reps)}
    sections = args.sections.split(",")
    unknown = set(sections) - set(run)
    if unknown:
        raise SystemExit(f"unknown section(s) {sorted(unknown)}; known: {', '.join(run)}")
    for name in sections:
        out[name] = run[name]()
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
