"""Benchmark of the uMPC-ART building blocks; prints one JSON object on stdout.

* DDVFA online learning (``lax.scan``) and vectorised classification, samples/s, for stream
  sizes 1e3..1e6, against a NumPy loop DDVFA (same algorithm, same results) in the same run.
* GMM EM (full covariance) time for N = 1e4..1e6, K = 2..8, against scikit-learn's
  ``GaussianMixture`` with the same tol / max_iter / reg_covar (also per EM iteration).
* One AMPC solve (7-DoF FR3 rigid-chain model with the contact model, iLQR) per second for
  horizons 20..50, plus its compile time; ``--ampc-worlds 1,64,1024`` also times one vmapped solve
  over that many worlds (joint states perturbed by 0.05 rad), in world solves per second.

Usage: ``python benchmarks/bench_assembly_blocks.py [--quick] [--ampc] [--sections ddvfa,gmm,ampc]
[--ddvfa-sizes ...] [--gmm-sizes ...] [--gmm-ks ...] [--ampc-worlds ...] [--baseline-max N]``. ``--quick`` runs the
small sizes (CPU, < 1 min); AMPC is skipped in quick mode unless ``--ampc`` (its XLA compile
takes 10-35 s per size on this 2-core CPU, more while it is loaded). Runs unchanged on a GPU.
"""
from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np
from timing import best_time, peer_threads

from cmpjax.learn import art
from cmpjax.learn import gmm as gmm_lib


def _numpy_ddvfa(X, rho_lb, rho_ub, alpha, beta, gamma, gamma_ref, max_nodes, max_cats):
    """NumPy loop DDVFA (single linkage): per-sample vectorised over categories, loop over samples."""
    d = X.shape[1]
    W = np.ones((max_nodes, max_cats, 2 * d))
    mask = np.zeros((max_nodes, max_cats), bool)
    n_nodes = 0
    n_cats = np.zeros(max_nodes, int)
    labels = np.empty(len(X), int)
    thr_g, thr_l = rho_lb * d ** gamma_ref, rho_ub * d ** gamma_ref
    for t, x in enumerate(X):
        I = np.concatenate([x, 1 - x])
        inter = np.minimum(I, W[:n_nodes]).sum(-1)
        wn = W[:n_nodes].sum(-1)
        T = (inter / (alpha + wn)) ** gamma
        M = wn ** gamma_ref * T
        m = mask[:n_nodes]
        TG = np.where(m, T, -np.inf).max(-1) if n_nodes else np.zeros(0)
        MG = np.where(m, M, -np.inf).max(-1) if n_nodes else np.zeros(0)
        ok = MG >= thr_g
        if ok.any():
            i = int(np.argmax(np.where(ok, TG, -np.inf)))
            okl = m[i] & (M[i] >= thr_l)
            if okl.any():
                j = int(np.argmax(np.where(okl, T[i], -np.inf)))
                W[i, j] = beta * np.minimum(I, W[i, j]) + (1 - beta) * W[i, j]
            elif n_cats[i] < max_cats:
                W[i, n_cats[i]] = I
                mask[i, n_cats[i]] = True
                n_cats[i] += 1
            labels[t] = i
        elif n_nodes < max_nodes:
            W[n_nodes, 0] = I
            mask[n_nodes, 0] = True
            n_cats[n_nodes] = 1
            labels[t] = n_nodes
            n_nodes += 1
        else:
            labels[t] = -1
    return labels


def bench_ddvfa(sizes, baseline_max):
    rng = np.random.default_rng(0)
    d = 24  # e.g. 6 channels x 4 pooled bins
    p = art.DDVFAParams(rho_lb=0.75, rho_ub=0.85, dim=d, max_nodes=32, max_cats=32)
    centers = rng.uniform(0.2, 0.8, size=(6, d))
    learn = jax.jit(lambda s, X: art.learn(p, s, X))
    classify = jax.jit(lambda s, X: art.classify(p, s, X))
    out = []
    for n in sizes:
        X = np.clip(centers[rng.integers(0, 6, n)] + 0.03 * rng.normal(size=(n, d)), 0, 1).astype(np.float32)
        Xj = jax.device_put(X)
        s0 = art.init(p)
        t_learn = best_time(lambda: learn(s0, Xj), reps=1 if n >= 100_000 else 2)
        state, (labels, _) = learn(s0, Xj)
        t_cls = best_time(lambda: classify(state, Xj), reps=3)
        row = {"n": n, "learn_s": t_learn, "learn_samples_per_s": n / t_learn,
               "classify_s": t_cls, "classify_samples_per_s": n / t_cls, "n_nodes": int(state.n_nodes)}
        if n <= baseline_max:
            t0 = time.perf_counter()
            ref = _numpy_ddvfa(X.astype(np.float64), 0.75, 0.85, 1e-3, 1.0, 3.0, 1.0, 32, 32)
            t_np = time.perf_counter() - t0
            row.update(numpy_learn_s=t_np, numpy_learn_samples_per_s=n / t_np, speedup_learn=t_np / t_learn,
                       labels_agree=float(np.mean(ref == np.asarray(labels))))
        out.append(row)
    return out


def bench_gmm(ns, ks, baseline_max):
    from sklearn.mixture import GaussianMixture

    rng = np.random.default_rng(1)
    D = 12  # [e_x, edot_x] (6+6)... the paper's z = [e, lambda_m] is 18-D; 12 keeps the run short
    out = []
    for n in ns:
        for k in ks:
            means = rng.normal(scale=4.0, size=(k, D))
            X = (means[rng.integers(0, k, n)] + rng.normal(size=(n, D))).astype(np.float32)
            Xj = jax.device_put(X)
            key = jax.random.PRNGKey(0)
            fit = lambda X: gmm_lib.fit(key, X, k, max_iter=100, tol=1e-3, reg=1e-6)  # noqa: E731
            t = best_time(lambda: fit(Xj), reps=1)
            _, info = fit(Xj)
            row = {"n": n, "k": k, "dim": D, "em_s": t, "em_iters": int(info.n_iter),
                   "em_s_per_iter": t / max(int(info.n_iter), 1), "mean_loglik": float(info.log_likelihood)}
            if n <= baseline_max:
                fitted = []

                def sk_fit():
                    sk = GaussianMixture(k, covariance_type="full", tol=1e-3, max_iter=100, reg_covar=1e-6,
                                         init_params="k-means++", random_state=0)
                    fitted.append(sk.fit(X))

                # one thread and scikit-learn's default thread count, keeping the faster (a 2-thread
                # OpenMP/BLAS pool on a busy 2-core machine can be many times slower than one thread)
                pt = peer_threads(sk_fit, "blas")
                ts, sk = pt["s"], fitted[-1]
                row.update(sklearn_s=ts, sklearn_threads=pt["threads"], sklearn_s_1thread=pt["s_1thread"],
                           sklearn_s_default=pt["s_default"], sklearn_iters=int(sk.n_iter_), sklearn_s_per_iter=ts / max(sk.n_iter_, 1),
                           sklearn_mean_loglik=float(sk.score(X)), speedup=ts / t,
                           speedup_per_iter=(ts / max(sk.n_iter_, 1)) / (t / max(int(info.n_iter), 1)))
            out.append(row)
    return out


def bench_ampc(horizons, worlds):
    from cmpjax.control import ampc
    from cmpjax.control import ilqr

    # FR3 modified-DH kinematics and identified Panda inertials (as in cmpjax.sim.robots, which
    # needs MuJoCo; the GPU machine has none, so the rows are repeated here).
    try:
        from cmpjax.sim.robots import FR3_ARMATURE, FR3_DH, FR3_FLANGE_D, FR3_INERTIALS, FR3_Q_HOME, FR3_TAU_MAX
    except ImportError:
        FR3_DH = ((0.0, 0.333, 0.0), (0.0, 0.0, -np.pi / 2), (0.0, 0.316, np.pi / 2), (0.0825, 0.0, np.pi / 2),
                  (-0.0825, 0.384, -np.pi / 2), (0.0, 0.0, np.pi / 2), (0.088, 0.0, np.pi / 2))
        FR3_INERTIALS = tuple((m, (0.0, 0.0, -0.05), (0.02, 0.02, 0.01, 0.0, 0.0, 0.0))
                              for m in (4.97, 0.65, 3.23, 3.59, 1.23, 1.67, 0.74))
        FR3_FLANGE_D, FR3_ARMATURE = 0.107, (0.1, 0.1, 0.1, 0.1, 0.05, 0.05, 0.05)
        FR3_Q_HOME = (0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4)
        FR3_TAU_MAX = (87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0)
    model = ampc.rigid_chain_model(FR3_DH, FR3_INERTIALS, flange_d=FR3_FLANGE_D, tcp_offset=(0, 0, 0.1),
                                   armature=FR3_ARMATURE)
    n = 7
    params = ampc.Params(model=model, dt=0.005, w_q=jnp.full(n, 100.0), w_qd=jnp.full(n, 1.0), w_u=jnp.full(n, 1e-3),
                             q_min=jnp.full(n, -3.0), q_max=jnp.full(n, 3.0), qd_max=jnp.full(n, 2.5),
                             tau_max=jnp.asarray(FR3_TAU_MAX), solver=ilqr.ILQRParams(max_iter=5))
    comp = ampc.ComplianceParams()
    q = jnp.asarray(FR3_Q_HOME, jnp.float32)
    p0, R0 = model.fk(q)
    out = []
    for H in horizons:
        p_ref = p0 + jnp.linspace(0, 1, H)[:, None] * jnp.array([0.0, 0.0, -0.02])
        R_ref = jnp.broadcast_to(R0, (H, 3, 3))

        def solve(q, qd):
            ref = ampc.make_reference(params, comp, q, p_ref, R_ref, jnp.zeros((H, 6)), 0.2,
                                      jnp.array([0.0, 0.0, -1.0]))
            return ampc.step(params, ampc.init(params, q, H), ampc.Inputs(q, qd, ref))

        for B in worlds:
            tick = jax.jit(solve if B == 1 else jax.vmap(solve))
            qs = q if B == 1 else q + 0.05 * jax.random.normal(jax.random.key(0), (B, n))
            t0 = time.perf_counter()
            jax.block_until_ready(tick(qs, jnp.zeros_like(qs)))
            t_compile = time.perf_counter() - t0
            t = best_time(lambda: tick(qs, jnp.zeros_like(qs)), reps=5 if B == 1 else 2)
            out.append({"horizon": H, "worlds": B, "ilqr_iters": params.solver.max_iter, "solve_s": t,
                        "solves_per_s": 1.0 / t, "world_solves_per_s": B / t, "compile_s": t_compile})
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes for a CPU run (< 1 min)")
    ap.add_argument("--ampc", action="store_true", help="include AMPC in --quick mode")
    ap.add_argument("--sections", default=None, help="comma list of ddvfa,gmm,ampc (default all; quick: no ampc)")
    ap.add_argument("--ddvfa-sizes", default=None, help="stream sizes (default 1e3..1e6; quick 1e3,1e4)")
    ap.add_argument("--gmm-sizes", default=None, help="EM sample counts (default 1e4..1e6; quick 1e4)")
    ap.add_argument("--gmm-ks", default=None, help="component counts (default 2,4,8; quick 2,4)")
    ap.add_argument("--ampc-worlds", default=None, help="AMPC batch sizes (vmapped worlds per solve; default 1), e.g. 1,64,1024")
    ap.add_argument("--baseline-max", type=int, default=None,
                    help="largest size that also runs the NumPy / scikit-learn baseline (default 1e5 ART, 1e6 EM)")
    args = ap.parse_args()
    ints = lambda s, d: [int(float(v)) for v in s.split(",")] if s else d  # noqa: E731
    q = args.quick
    if args.sections:
        sections = args.sections.split(",")
    else:
        sections = ["ddvfa", "gmm"] + (["ampc"] if args.ampc or not q else [])
    dev = jax.devices()[0]
    res = {"benchmark": "assembly_blocks", "device": getattr(dev, "device_kind", str(dev)),
           "platform": dev.platform, "backend": jax.default_backend(), "jax": jax.__version__,
           "quick": q}
    if "ddvfa" in sections:
        sizes = ints(args.ddvfa_sizes, [1_000, 10_000] if q else [1_000, 10_000, 100_000, 1_000_000])
        res["ddvfa"] = bench_ddvfa(sizes, baseline_max=args.baseline_max or (10_000 if q else 100_000))
    if "gmm" in sections:
        res["gmm"] = bench_gmm(ints(args.gmm_sizes, [10_000] if q else [10_000, 100_000, 1_000_000]),
                               ints(args.gmm_ks, [2, 4] if q else [2, 4, 8]),
                               baseline_max=args.baseline_max or (10_000 if q else 1_000_000))
    if "ampc" in sections:
        res["ampc"] = bench_ampc([20] if q else [20, 50], ints(args.ampc_worlds, [1]))
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
