"""Modified (Craig) Denavit-Hartenberg kinematics of a serial revolute chain, in JAX.

Row ``i`` is ``(a_{i-1}, d_i, alpha_{i-1})`` [m, m, rad]; link frame ``i`` follows from frame
``i - 1`` by ``RotX(alpha) TransX(a) RotZ(theta_i) TransZ(d)`` and joint ``i`` turns about its z
axis. ``robots.FR3_DH`` is the FR3's table (its MuJoCo bodies ``fr3_link{i}`` sit in these frames).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp


def mdh(a, d, alpha, theta):
    """``(R (3, 3), p (3,))`` of one modified-DH row at joint angle ``theta`` [rad]."""
    ca, sa, ct, st = jnp.cos(alpha), jnp.sin(alpha), jnp.cos(theta), jnp.sin(theta)
    zero, one = jnp.zeros_like(theta), jnp.ones_like(theta)
    R = jnp.stack([jnp.stack([ct, -st, zero]), jnp.stack([st * ca, ct * ca, -sa * one]),
                   jnp.stack([st * sa, ct * sa, ca * one])])
    p = jnp.stack([a * one, -sa * d * one, ca * d * one])
    return R, p


def link_frames(dh, q):
    """World (= base) frames of links ``1 .. n``: ``R (n, 3, 3)``, origins ``o (n, 3)`` [m], for joint
    angles ``q (n,)`` and the DH table ``dh (n, 3)``."""
    dh = jnp.asarray(dh, q.dtype)

    def body(c, row):
        R, p = c
        Ri, pi = mdh(row[0][0], row[0][1], row[0][2], row[1])
        p = p + R @ pi
        R = R @ Ri
        return (R, p), (R, p)

    _, (Rs, ps) = jax.lax.scan(body, (jnp.eye(3, dtype=q.dtype), jnp.zeros(3, q.dtype)), (dh, q))
    return Rs, ps


def point_jacobian(dh, q, link, point):
    """Translational Jacobian ``(3, n)`` of a point fixed on link ``link`` (1-based, a traced int is
    fine) at ``point (3,)`` in that link's frame; also returns the point in the world ``(3,)``.

    Column ``i`` is ``z_i x (x - o_i)`` for the joints ``i <= link`` that move the link, zero beyond.
    A force ``F (3,)`` at the point is the generalized force ``J^T F`` on the joints.
    """
    Rs, os = link_frames(dh, q)
    k = jnp.asarray(link) - 1
    x = os[k] + Rs[k] @ jnp.asarray(point, q.dtype)
    z = Rs[:, :, 2]
    cols = jnp.cross(z, x[None] - os)                                 # (n, 3)
    moves = jnp.arange(q.shape[0]) <= k
    return jnp.where(moves[:, None], cols, 0.0).T, x
