"""DQ-CMP and its baseline DQ-DMP as registered methods (DQ-CMP Sec. V-B).

Both run the same DQ-DMP and screw-error impedance (:mod:`cmpjax.methods.dq_cmp.execution`); they
differ in the feed-forward wrench. A method ``train``s from the run's data stages into one ``.npz``
model, ``load``s it, and gives the feed-forward wrench-primitive weights ``(B, A, 6, N)`` for a
batch of start poses ``(B, A, 8)`` (``feed_forward``); DQ-DMP's are zero. With several arms DQ-CMP
fits one GP per arm, on that arm's start pose.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from cmpjax.io.runs import atomic_savez, load_npz
from cmpjax.learn import gp
from cmpjax.primitives import wrench_primitive


class DQDMP:
    """The trajectory-only baseline: the DQ-DMP tracked without feed-forward."""
    name = "dq_dmp"

    @staticmethod
    def train(ctx, path: str) -> dict:
        atomic_savez(path, n_basis=ctx.dmp_config.n_basis)
        return {}

    @staticmethod
    def load(path: str) -> dict:
        return {"n_basis": int(load_npz(path)["n_basis"])}

    @staticmethod
    def feed_forward(model: dict, x0) -> np.ndarray:
        return np.zeros(tuple(x0.shape[:2]) + (6, model["n_basis"]), np.float32)


class DQCMP:
    """DQ-CMP: the wrench primitive predicted at the start pose by the SE(3) GP (eqs. 12-17).

    Model, per arm ``a`` (leading axis of every array): the GP's hyperparameters and training set
    (start poses ``X (A, J, 8)``, flattened weights ``Y (A, J, 6 N)``) and the targets' mean
    ``mean (A, 6 N)`` subtracted before the zero-mean GP (``gp.center``; zeros without it).
    """
    name = "dq_cmp"

    @staticmethod
    def train(ctx, path: str) -> dict:
        from cmpjax.geometry import dual_quaternion as dq
        rec = load_npz(ctx.path("record.npz"))
        Xs = dq.from_pose(jnp.asarray(rec["pos"]), jnp.asarray(rec["quat"]))            # (J, A, 8)
        Ys = np.asarray(wrench_primitive.flatten_weights(jnp.asarray(rec["weights"])), np.float64)   # (J, A, 6N)
        fits = [DQCMP._fit_arm(ctx.cfg.gp, Xs[:, a], Ys[:, a]) for a in range(Xs.shape[1])]
        stack = lambda k: np.stack([np.asarray(f[k]) for f in fits])
        atomic_savez(path, **{k: stack(k) for k in ("X", "Y", "mean", "log_lengthscale", "log_signal_var", "log_noise_var")},
                     n_basis=ctx.dmp_config.n_basis)
        model = DQCMP.load(path)
        loo = DQCMP.leave_one_out(model)
        out = {k: float(np.mean(stack(k))) for k in ("lengthscale", "signal_var", "noise_var")}
        lml = [f["lml"] for f in fits if f["lml"] is not None]
        return {**out, "lml": float(np.sum(lml)) if lml else None, "loo_weight_rmse": loo}

    @staticmethod
    def _fit_arm(cfg_gp, X, Y) -> dict:
        """One arm's GP: start poses ``X (J, 8)``, flattened weights ``Y (J, 6N)`` (marginal likelihood)."""
        mean = Y.mean(0) if cfg_gp.center else np.zeros(Y.shape[1])
        Yc = jnp.asarray(Y - mean, X.dtype)
        init = gp.make_hyper(lengthscale=cfg_gp.lengthscale, signal_var=max(float(np.var(Y - mean)), 1e-6),
                             noise_var=max(1e-2 * float(np.var(Y - mean)), 1e-8), dtype=X.dtype)
        hyper, lml = gp.fit_hyper(X, Yc, init=init, steps=cfg_gp.steps, learning_rate=cfg_gp.learning_rate)
        return {"X": X, "Y": Yc, "mean": mean, "log_lengthscale": hyper.log_lengthscale,
                "log_signal_var": hyper.log_signal_var, "log_noise_var": hyper.log_noise_var,
                "lengthscale": hyper.lengthscale, "signal_var": hyper.signal_var, "noise_var": hyper.noise_var,
                "lml": float(lml[-1]) if len(lml) else None}

    @staticmethod
    def load(path: str) -> dict:
        d = load_npz(path)
        posts = []
        for a in range(d["X"].shape[0]):
            X, Y = jnp.asarray(d["X"][a]), jnp.asarray(d["Y"][a])
            hyper = gp.GPHyper(*(jnp.asarray(d[k][a], X.dtype) for k in ("log_lengthscale", "log_signal_var", "log_noise_var")))
            posts.append(gp.condition(hyper, X, Y))
        return {"posts": posts, "mean": d["mean"], "n_basis": int(d["n_basis"]), "Y": d["Y"]}

    @staticmethod
    def predict_weights(model: dict, x0) -> np.ndarray:
        """GP-predicted weights ``(B, A, 6, N)`` at start poses ``x0 (B, A, 8)`` (eq. 15), each arm's
        from its own GP."""
        arms = [np.asarray(gp.predict(post, x0[:, a])[0]) + model["mean"][a] for a, post in enumerate(model["posts"])]
        return np.asarray(wrench_primitive.unflatten_weights(np.stack(arms, 1), model["n_basis"]), np.float32)

    feed_forward = predict_weights

    @staticmethod
    def leave_one_out(model: dict) -> dict:
        """RMS over weights [N] of each training pose's weights predicted from the others, against
        predicting the others' mean (what a GP with no pose information would give); mean over arms."""
        gp_err, mean_err = [], []
        for post, Y in zip(model["posts"], np.asarray(model["Y"])):
            J = Y.shape[0]
            for j in range(J):
                keep = np.arange(J) != j
                p = gp.condition(post.hyper, post.X[keep], jnp.asarray(Y[keep]))
                m, _ = gp.predict(p, post.X[j:j + 1])
                gp_err.append(float(np.sqrt(np.mean((np.asarray(m)[0] - Y[j]) ** 2))))
                mean_err.append(float(np.sqrt(np.mean((Y[keep].mean(0) - Y[j]) ** 2))))
        return {"gp": float(np.mean(gp_err)), "others_mean": float(np.mean(mean_err))}
