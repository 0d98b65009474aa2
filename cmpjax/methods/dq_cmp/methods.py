"""DQ-CMP and its baseline DQ-DMP as registered methods (DQ-CMP Sec. V-B).

Both run the same DQ-DMP and screw-error impedance (:mod:`cmpjax.methods.dq_cmp.execution`); they
differ in the feed-forward wrench. A method ``train``s from the run's data stages into one ``.npz``
model, ``load``s it, and gives the feed-forward wrench-primitive weights for a batch of start poses
(``feed_forward``); DQ-DMP's are zero.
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
        return np.zeros((x0.shape[0], 6, model["n_basis"]), np.float32)


class DQCMP:
    """DQ-CMP: the wrench primitive predicted at the start pose by the SE(3) GP (eqs. 12-17).

    Model: the GP's hyperparameters and training set (start poses ``X (J, 8)``, flattened weights
    ``Y (J, 6 N)``) and the targets' mean ``mean (6 N,)`` that is subtracted before the zero-mean GP
    (``gp.center``; zeros without it).
    """
    name = "dq_cmp"

    @staticmethod
    def train(ctx, path: str) -> dict:
        from cmpjax.geometry import dual_quaternion as dq
        rec = load_npz(ctx.path("record.npz"))
        X = dq.from_pose(jnp.asarray(rec["pos"]), jnp.asarray(rec["quat"]))
        Y = np.asarray(wrench_primitive.flatten_weights(jnp.asarray(rec["weights"])), np.float64)
        mean = Y.mean(0) if ctx.cfg.gp.center else np.zeros(Y.shape[1])
        Yc = jnp.asarray(Y - mean, X.dtype)
        init = gp.make_hyper(lengthscale=ctx.cfg.gp.lengthscale, signal_var=max(float(np.var(Y - mean)), 1e-6),
                             noise_var=max(1e-2 * float(np.var(Y - mean)), 1e-8), dtype=X.dtype)
        hyper, lml = gp.fit_hyper(X, Yc, init=init, steps=ctx.cfg.gp.steps, learning_rate=ctx.cfg.gp.learning_rate)
        atomic_savez(path, X=np.asarray(X), Y=np.asarray(Yc), mean=mean, n_basis=ctx.dmp_config.n_basis,
                     log_lengthscale=np.asarray(hyper.log_lengthscale), log_signal_var=np.asarray(hyper.log_signal_var),
                     log_noise_var=np.asarray(hyper.log_noise_var))
        model = DQCMP.load(path)
        loo = DQCMP.leave_one_out(model)
        return {"lengthscale": float(hyper.lengthscale), "signal_var": float(hyper.signal_var),
                "noise_var": float(hyper.noise_var), "lml": float(lml[-1]) if len(lml) else None,
                "loo_weight_rmse": loo}

    @staticmethod
    def load(path: str) -> dict:
        d = load_npz(path)
        X, Y = jnp.asarray(d["X"]), jnp.asarray(d["Y"])
        hyper = gp.GPHyper(*(jnp.asarray(d[k], X.dtype) for k in ("log_lengthscale", "log_signal_var", "log_noise_var")))
        return {"post": gp.condition(hyper, X, Y), "mean": d["mean"], "n_basis": int(d["n_basis"]), "Y": d["Y"]}

    @staticmethod
    def predict_weights(model: dict, x0) -> np.ndarray:
        """GP-predicted weights ``(B, 6, N)`` at start poses ``x0 (B, 8)`` (eq. 15)."""
        mean, _ = gp.predict(model["post"], x0)
        return np.asarray(wrench_primitive.unflatten_weights(np.asarray(mean) + model["mean"], model["n_basis"]), np.float32)

    feed_forward = predict_weights

    @staticmethod
    def leave_one_out(model: dict) -> dict:
        """RMS over weights [N] of each training pose's weights predicted from the others, against
        predicting the others' mean (what a GP with no pose information would give)."""
        post, Y = model["post"], np.asarray(model["Y"])
        J = Y.shape[0]
        gp_err, mean_err = [], []
        for j in range(J):
            keep = np.arange(J) != j
            p = gp.condition(post.hyper, post.X[keep], jnp.asarray(Y[keep]))
            m, _ = gp.predict(p, post.X[j:j + 1])
            gp_err.append(float(np.sqrt(np.mean((np.asarray(m)[0] - Y[j]) ** 2))))
            mean_err.append(float(np.sqrt(np.mean((Y[keep].mean(0) - Y[j]) ** 2))))
        return {"gp": float(np.mean(gp_err)), "others_mean": float(np.mean(mean_err))}
