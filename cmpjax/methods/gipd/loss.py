"""GIPD geometric trajectory objective after decoding (GIPD eqs. 16-18).

``L = lambda_p L_p + lambda_R L_R + lambda_K L_K + lambda_n L_n`` per example (eq. 16), averaged over
the leading (batch) axes, where over the ``T`` samples of a horizon

- ``L_p`` = mean ``|p_hat - p|^2`` (m^2),
- ``L_R`` = mean squared quaternion geodesic angle (rad^2), invariant to ``q -> -q``,
- ``L_K`` = mean squared affine-invariant distance ``|log(A^-1/2 B A^-1/2)|_F^2`` (eq. 17),
- ``L_n`` = ``sum nu gamma atan2(|n_hat x n|, n_hat.n) / (sum nu gamma + eps)`` (eq. 18, rad; signed:
  ``n`` and ``-n`` differ by pi).
"""
from __future__ import annotations

import jax.numpy as jnp
from flax import struct

from cmpjax.geometry import quaternion as quat
from cmpjax.geometry import sphere, spd
from cmpjax.primitives.gip import GIPTrajectory


@struct.dataclass
class LossWeights:
    """``lambda_p, lambda_R, lambda_K, lambda_n`` of eq. 16 and ``eps`` of eq. 18 (pytree: vmappable).

    The paper gives no values. With all weights 1 (the defaults here) the position term, in m^2,
    is negligible for centimetre motions (measured: 0.04% of the gradient norm at a trained
    policy); :func:`balanced_weights` gives every term the same scale.
    """

    lambda_p: jnp.ndarray = 1.0
    lambda_R: jnp.ndarray = 1.0
    lambda_K: jnp.ndarray = 1.0
    lambda_n: jnp.ndarray = 1.0
    eps: jnp.ndarray = 1e-6


def direction_loss(n_hat, n, nu, gamma, eps=1e-6):
    """GIPD eq. 18 over the time axis: ``(..., T, 3), (..., T) -> (...)`` rad.

    A horizon with no valid frame (all ``nu gamma = 0``) contributes 0.
    """
    w = nu * gamma
    err = sphere.signed_angle_error(n_hat, n)
    return jnp.sum(w * err, axis=-1) / (jnp.sum(w, axis=-1) + eps)


# Smallest predicted stiffness eigenvalue the eq. 17 term takes at face value, in the units of K
# (the policy's k_ref: 1e-3 k_ref = 1.5 N/m at 1500 N/m); below it the prediction is floored there
# (spd.airm_distance_sq): an untrained network's near-singular K otherwise gives NaN in float32.
K_EIG_FLOOR = 1e-3
# ... and the largest (1e3 k_ref = 1.5e6 N/m, 1000x any label): above it the prediction is clipped
# there. An untrained network decoding from a perturbed chart (policy.boundary_noise) reached
# eigenvalues of 3e7 beside 0.2, whose float32 AIRM distance is NaN. Float32 keeps a clipped
# matrix SPD while eps * ceiling (1.2e-4) stays below the floor.
K_EIG_CEIL = 1e3


def geometric_terms(pred: GIPTrajectory, target: GIPTrajectory, nu, gamma, eps=1e-6) -> dict:
    """Per-example terms ``L_p, L_R, L_K, L_n`` of eqs. 16-18, each of shape ``(...)`` (leading axes).

    Args:
      pred, target: :class:`GIPTrajectory` with ``p (..., T, 3)``, ``q (..., T, 4)``, ``K (..., T, 3, 3)``
        (SPD), ``n (..., T, 3)``.
      nu, gamma: ``(..., T)`` validity and confidence of the target direction (eq. 18).
    """
    L_p = jnp.mean(jnp.sum((pred.p - target.p) ** 2, axis=-1), axis=-1)
    L_R = jnp.mean(quat.distance(pred.q, target.q) ** 2, axis=-1)
    L_K = jnp.mean(spd.airm_distance_sq(pred.K, target.K, eig_floor=K_EIG_FLOOR, eig_ceil=K_EIG_CEIL), axis=-1)
    L_n = direction_loss(pred.n, target.n, nu, gamma, eps)
    return {"L_p": L_p, "L_R": L_R, "L_K": L_K, "L_n": L_n}


def geometric_loss(pred: GIPTrajectory, target: GIPTrajectory, nu, gamma,
                   weights: LossWeights = LossWeights()):
    """GIPD eq. 16 averaged over the leading axes: ``(loss, metrics)`` with the mean of each term."""
    t = geometric_terms(pred, target, nu, gamma, weights.eps)
    per = (weights.lambda_p * t["L_p"] + weights.lambda_R * t["L_R"] + weights.lambda_K * t["L_K"]
           + weights.lambda_n * t["L_n"])
    return jnp.mean(per), {k: jnp.mean(v) for k, v in t.items()}


# Floors of the label scales in balanced_weights (m^2, rad^2, AIRM^2, rad): a channel whose labels
# barely move within a horizon is not amplified past them.
SCALE_FLOORS = {"L_p": 1e-6, "L_R": 1e-4, "L_K": 1e-3, "L_n": 1e-2}


def hold_prediction(target: GIPTrajectory, p_b, q_b, K_b, n_b) -> GIPTrajectory:
    """The trivial prediction that holds the boundary state ``(..., ·)`` over the target's ``T`` samples."""
    T = target.p.shape[-2]
    hold = lambda x, nd: jnp.broadcast_to(jnp.expand_dims(x, -nd - 1), x.shape[:-nd] + (T,) + x.shape[-nd:])
    return GIPTrajectory(p=hold(p_b, 1), q=hold(q_b, 1), K=hold(K_b, 2), n=hold(n_b, 1))


def balanced_weights(target: GIPTrajectory, p_b, q_b, K_b, n_b, nu, gamma, eps=1e-6) -> LossWeights:
    """Eq. 16's weights by the rule *each term divided by its label scale*: ``lambda_i = 1 / s_i``
    with ``s_i`` the mean of term ``i`` for the prediction that holds the boundary state
    (:func:`hold_prediction`), i.e. how far the labels move within a horizon in that term's own
    units (m^2, rad^2, squared AIRM, rad), floored at :data:`SCALE_FLOORS`. A policy that only holds
    its boundary then scores 1 in every term, so each channel starts with a comparable share of the
    gradient whatever its units.

    Args: the targets ``(M, T, ·)`` of a training set, its boundary values ``(M, ·)`` and eq. 18's
    ``nu, gamma (M, T)``.
    """
    t = geometric_terms(hold_prediction(target, p_b, q_b, K_b, n_b), target, nu, gamma, eps)
    w = {k: 1.0 / jnp.maximum(jnp.mean(v), SCALE_FLOORS[k]) for k, v in t.items()}
    return LossWeights(lambda_p=w["L_p"], lambda_R=w["L_R"], lambda_K=w["L_K"], lambda_n=w["L_n"], eps=eps)
