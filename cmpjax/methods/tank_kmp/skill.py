"""The bearing-ring skill learned from demonstrations (Energy tanks Sec. V-B, the OFFLINE part of
Fig. 2): a GMM over time and pose, GMR to a reference distribution, a KMP over it.

``xi`` (7,) is the TCP position [m], its orientation as the axis-angle rotation from the skill's
start orientation ``quat0`` [rad] (world frame: a chart centred on the task's orientations, away
from its cut), and the gripper state in [0, 1]. The input ``s`` is time over the skill's
duration, in [0, 1]: the paper's length scale ``l = 7e-3`` is of that order against ``N = 200``
inputs (spacing ``5e-3``); in seconds it would leave the KMP as 200 unconnected points.

Reference covariances are kept per DoF (their diagonal): a DoF-specific via-point (eq. 17) then
constrains one DoF's KMP only, and each DoF's KMP is cheap enough to evaluate every control tick
(``primitives.kmp.predict_diag_local``). The variance that sets the tanks' dissipation (eq. 15)
is the KMP's predictive variance (eq. 11) of the learned, uncorrected skill, in the units of the
demonstrations: eq. 11 divided by ``lambda2`` (at a reference input the bracket of eq. 11 is about
``lambda2 Sigma_n``, so this matches the reference variance there; the paper's ``alpha = 1``
multiplies it). Via-points collapse the corrected skill's variance to ``gamma`` where they are;
the tanks keep the learned one, else every correction would hold the robot compliant there.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cmpjax.geometry import quaternion
from cmpjax.learn import gmm
from cmpjax.primitives import kmp


@struct.dataclass
class Skill:
    """A learned skill on ``N`` reference inputs: ``s (N,)`` in [0, 1]; GMR means ``mu (N, 7)`` and
    variances ``var (N, 7)`` of ``xi`` (module docstring); the learned KMP's predictive variance of
    the six Cartesian DoFs ``kmp_var (N, 6)``; ``quat0 (4,)``; ``duration ()`` [s]; the gripper's
    close and open times ``grip (2,)`` [s] (where the KMP's gripper mean crosses 0.5)."""

    s: jnp.ndarray
    mu: jnp.ndarray
    var: jnp.ndarray
    kmp_var: jnp.ndarray
    quat0: jnp.ndarray
    duration: jnp.ndarray
    grip: jnp.ndarray


def demo_xi(tcp_pos, tcp_quat, quat0, grip) -> np.ndarray:
    """``(..., 7)`` ``xi`` of TCP poses ``tcp_pos (..., 3)``, ``tcp_quat (..., 4)`` and gripper states ``grip (...,)``."""
    rot = np.asarray(quaternion.log_at(jnp.asarray(quat0, jnp.float32), jnp.asarray(tcp_quat, jnp.float32)))
    return np.concatenate([np.asarray(tcp_pos), rot, np.asarray(grip)[..., None]], -1)


def fit_skill(key, t, xi, duration: float, quat0, *, n_components: int = 24, n_ref: int = 200,
              params: kmp.KMPParams | None = None, reg: float = 1e-7) -> Skill:
    """Fit the skill to ``D`` demonstrations: ``t (D, T)`` [s], ``xi (D, T, 7)``.

    Raises:
      ValueError: shapes that do not match, or fewer samples than ``n_components``.
    """
    t, xi = np.asarray(t, float), np.asarray(xi, float)
    if t.ndim != 2 or xi.shape != t.shape + (7,):
        raise ValueError(f"need t (D, T) and xi (D, T, 7), got {t.shape} and {xi.shape}")
    if t.size < n_components:
        raise ValueError(f"{t.size} samples cannot fit {n_components} components")
    params = params or kmp.KMPParams(lengthscale=7e-3, lambda1=1e-3, lambda2=1e-2, alpha=1.0)
    X = np.concatenate([(t / duration).reshape(-1, 1), xi.reshape(-1, 7)], 1)
    with jax.enable_x64(True):
        g, _ = gmm.fit(key, jnp.asarray(X), n_components, reg=reg, max_iter=200)
        s = jnp.linspace(0.0, 1.0, n_ref)
        mu, cov = gmm.gmr(g, s[:, None], (0,), tuple(range(1, 8)))
        var = jnp.maximum(jnp.diagonal(cov, axis1=-2, axis2=-1), reg)
        kv = []
        for o in range(6):
            ref = kmp.reference(s, mu[:, o:o + 1], var[:, o, None, None])
            kv.append(kmp.predict(params, ref, s)[1][:, 0, 0])
        kmp_var = jnp.stack(kv, -1) / params.lambda2
        mu, var, kmp_var = (np.asarray(a) for a in (mu, var, kmp_var))
    grip_on = mu[:, 6] >= 0.5
    close = float(np.argmax(grip_on)) if grip_on.any() else np.inf
    open_ = float(len(grip_on) - 1 - np.argmax(grip_on[::-1]) + 1) if grip_on.any() else np.inf
    grip = np.array([close, open_]) / (n_ref - 1) * duration
    f = jnp.float32
    return Skill(s=jnp.asarray(np.asarray(s), f), mu=jnp.asarray(mu, f), var=jnp.asarray(var, f),
                 kmp_var=jnp.asarray(np.maximum(kmp_var, 0.0), f), quat0=jnp.asarray(quat0, f),
                 duration=jnp.asarray(duration, f), grip=jnp.asarray(grip, f))
