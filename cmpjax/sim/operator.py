"""A simulated human operator who corrects the robot by pushing on its body (Energy tanks Sec. V:
a person touches any link of a torque-controlled arm to move its skill).

One operator (one world) pushes link ``link`` of the FR3 at ``point`` (in that link's DH frame)
with a force along ``direction`` (world, unit): the TCP displacement the person wants. The push
starts at ``t_start``, rises to ``force`` newtons over ``ramp_s`` seconds (minimum-jerk, like a
hand leaning in), carries a physiological tremor (``tremor`` relative amplitude at ``tremor_hz``),
eases off over the last ``EASE_M`` before the TCP has moved ``distance`` metres along
``direction`` from where it was when the push began (a person steers their hand to a target, they
do not keep pushing a robot that yields), and is let go, over another ``ramp_s``, once within
``REACHED_M`` of it, or after ``max_push_s`` (the person gives up). The force acts on the arm's joints as the generalized force ``J_p^T F`` of a point force
(``geometry.dh.point_jacobian``; the arm's base at the world origin), which a task applies on
its tracked arm joints through ``Task.joint_torque``, so every observer sees it as an external
torque, exactly as a push on that link.

Ground truth: ``intent (6,)`` marks, per Cartesian DoF ``[x, y, z, rx, ry, rz]`` of the TCP, when
the person means to correct it: the translational DoFs whose share of ``direction`` is at least
``INTENT_SHARE`` while the push is above ``INTENT_LEVEL`` of its plateau; the rotational DoFs are
never intended (a pure force; the moment it makes about the TCP is a side effect).

Parameters are a pytree with one leading ``(B,)`` axis per batch of operators
(:func:`sample_operators`); every function here is written for one world.

A person correcting a *moving* skill (the bearing ring of Sec. V-B) is a :class:`GuideParams`:
a few pushes, each leading the TCP along one direction to a level (over an obstacle, over to a
moved station) during its own time window (:func:`sample_guides`, :func:`guide_step`,
:func:`guide_joint_torque`).
"""
from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

from cmpjax.geometry import dh as dh_kin
from cmpjax.sim import robots

INTENT_SHARE = 0.5        # |direction_i| at least this: DoF i is one the person means to move
INTENT_LEVEL = 0.1        # the push counts as intended once above this fraction of its plateau
EASE_M = 0.02             # m: the force falls linearly to zero over the last EASE_M before the target
REACHED_M = 0.005         # m: within this of the target the person lets go
# Where a person can put a hand: links 3-7 (the upper arm to the wrist), a point on the link's
# surface about its capsule (reconstruction of the FR3's shape, robots.FR3_CAPSULES).
TOUCHABLE_LINKS = (3, 4, 5, 6, 7)


@struct.dataclass
class OperatorParams:
    """One operator's push (module docstring). Shapes for one world: ``link ()`` int32 (1-7),
    ``point (3,)`` [m] in the link frame, ``direction (3,)`` unit (world), ``distance ()`` [m],
    ``force ()`` [N], ``t_start ()``, ``ramp_s ()``, ``max_push_s ()`` [s], ``tremor ()`` (relative),
    ``tremor_hz ()`` [Hz], ``tremor_phase ()`` [rad]."""

    link: jnp.ndarray
    point: jnp.ndarray
    direction: jnp.ndarray
    distance: jnp.ndarray
    force: jnp.ndarray
    t_start: jnp.ndarray
    ramp_s: jnp.ndarray
    max_push_s: jnp.ndarray
    tremor: jnp.ndarray
    tremor_hz: jnp.ndarray
    tremor_phase: jnp.ndarray


@struct.dataclass
class OperatorState:
    """``anchor (3,)``: the TCP position when the push began (tracked until then); ``t_release ()``:
    when the person began to let go [s] (``inf`` before)."""

    anchor: jnp.ndarray
    t_release: jnp.ndarray


def operator_params(*, link, point, direction, distance, force, t_start, ramp_s=0.3, max_push_s=3.0,
                    tremor=0.05, tremor_hz=9.0, tremor_phase=0.0) -> OperatorParams:
    """One operator's :class:`OperatorParams` (float32), checked.

    Raises:
      ValueError: a link outside 1-7, a zero direction, a negative force or distance, a ramp of 0 s.
    """
    import numpy as np
    d = np.asarray(direction, float)
    if not 1 <= int(link) <= len(robots.FR3_DH):
        raise ValueError(f"link must be an FR3 link in 1..{len(robots.FR3_DH)}, got {link}")
    if d.shape != (3,) or not np.linalg.norm(d) > 0:
        raise ValueError(f"direction must be a non-zero (3,) vector, got {direction!r}")
    for name, v in (("force", force), ("distance", distance), ("tremor", tremor)):
        if not float(v) >= 0:
            raise ValueError(f"{name} must be >= 0, got {v}")
    if not float(ramp_s) > 0:
        raise ValueError(f"ramp_s must be > 0, got {ramp_s}")
    f = jnp.float32
    return OperatorParams(link=jnp.asarray(int(link), jnp.int32), point=jnp.asarray(point, f),
                          direction=jnp.asarray(d / np.linalg.norm(d), f), distance=jnp.asarray(distance, f),
                          force=jnp.asarray(force, f), t_start=jnp.asarray(t_start, f), ramp_s=jnp.asarray(ramp_s, f),
                          max_push_s=jnp.asarray(max_push_s, f), tremor=jnp.asarray(tremor, f),
                          tremor_hz=jnp.asarray(tremor_hz, f), tremor_phase=jnp.asarray(tremor_phase, f))


def sample_operators(key, n: int, direction, *, distance=(0.03, 0.08), force=(5.0, 30.0), t_start=(0.5, 1.5),
                     ramp_s=(0.2, 0.5), max_push_s=3.0, tremor=(0.02, 0.08), tremor_hz=(8.0, 12.0),
                     links=TOUCHABLE_LINKS) -> OperatorParams:
    """``n`` operators (leading ``(n,)``) who all mean the correction ``direction (3,)`` (world), with
    uniformly drawn distances [m], plateau forces [N], start and ramp times [s], tremor, the link
    (from ``links``) and a contact point on that link's capsule surface."""
    ks = jax.random.split(key, 10)
    u = lambda k, lo_hi: jax.random.uniform(k, (n,), minval=lo_hi[0], maxval=lo_hi[1])
    link = jnp.asarray(links, jnp.int32)[jax.random.randint(ks[0], (n,), 0, len(links))]
    point = jax.vmap(_surface_point)(link, jax.random.uniform(ks[1], (n,)), jax.random.uniform(ks[2], (n,)))
    d = jnp.asarray(direction, jnp.float32)
    if d.shape != (3,) or not float(jnp.linalg.norm(d)) > 0:
        raise ValueError(f"direction must be a non-zero (3,) vector, got {direction!r}")
    return OperatorParams(link=link, point=point, direction=jnp.broadcast_to(d / jnp.linalg.norm(d), (n, 3)),
                          distance=u(ks[3], distance), force=u(ks[4], force), t_start=u(ks[5], t_start),
                          ramp_s=u(ks[6], ramp_s), max_push_s=jnp.full((n,), max_push_s, jnp.float32),
                          tremor=u(ks[7], tremor), tremor_hz=u(ks[8], tremor_hz),
                          tremor_phase=u(ks[9], (0.0, 2 * math.pi)))


def _surface_point(link, s, phi):
    """A point on the surface of link ``link``'s first capsule (``robots.FR3_CAPSULES``): ``s`` in
    [0, 1] along its axis, ``phi`` in [0, 1] of a turn around it."""
    caps = [next(c for c, l in zip(robots.FR3_CAPSULES, robots.FR3_CAPSULE_LINK) if l == i) for i in range(1, 8)]
    p0 = jnp.asarray([c[0][0] for c in caps], jnp.float32)[link - 1]
    p1 = jnp.asarray([c[0][1] for c in caps], jnp.float32)[link - 1]
    r = jnp.asarray([c[1] for c in caps], jnp.float32)[link - 1]
    axis = (p1 - p0) / jnp.linalg.norm(p1 - p0)
    helper = jnp.where(jnp.abs(axis[0]) < 0.9, jnp.array([1.0, 0, 0]), jnp.array([0, 1.0, 0]))
    e1 = jnp.cross(axis, helper)
    e1 = e1 / jnp.linalg.norm(e1)
    e2 = jnp.cross(axis, e1)
    ang = 2 * jnp.pi * phi
    return p0 + s * (p1 - p0) + r * (jnp.cos(ang) * e1 + jnp.sin(ang) * e2)


def init(params: OperatorParams, tcp_pos) -> OperatorState:
    """Before the push: anchored at the TCP ``tcp_pos (3,)``, not released."""
    return OperatorState(anchor=jnp.asarray(tcp_pos, jnp.float32), t_release=jnp.asarray(jnp.inf, jnp.float32))


def _min_jerk(u):
    u = jnp.clip(u, 0.0, 1.0)
    return u ** 3 * (10.0 - 15.0 * u + 6.0 * u * u)


def step(params: OperatorParams, state: OperatorState, t, tcp_pos):
    """The push at time ``t`` [s] with the TCP at ``tcp_pos (3,)``: returns ``(state, force (3,) [N]
    in the world, intent (6,) bool)`` (module docstring)."""
    p = params
    before = t < p.t_start
    anchor = jnp.where(before, tcp_pos, state.anchor)
    moved = jnp.dot(tcp_pos - anchor, p.direction)
    done = (moved >= p.distance - REACHED_M) | (t - p.t_start >= p.max_push_s)
    let_go = ~before & jnp.isinf(state.t_release) & done
    t_release = jnp.where(let_go, t, state.t_release)
    rise = _min_jerk((t - p.t_start) / p.ramp_s)
    fall = 1.0 - _min_jerk(jnp.where(jnp.isinf(t_release), 0.0, (t - t_release) / p.ramp_s))
    envelope = rise * fall
    ease = jnp.clip((p.distance - moved) / EASE_M, 0.0, 1.0)
    shake = 1.0 + p.tremor * jnp.sin(2.0 * jnp.pi * p.tremor_hz * t + p.tremor_phase)
    force = p.force * envelope * ease * shake * p.direction
    on = envelope >= INTENT_LEVEL
    intent = jnp.concatenate([on & (jnp.abs(p.direction) >= INTENT_SHARE), jnp.zeros(3, bool)])
    return OperatorState(anchor=anchor, t_release=t_release), force, intent


def replay(params: OperatorParams, state0: OperatorState, t, tcp_pos):
    """The push over a logged episode of one world: ``force (T, 3)`` and ``intent (T, 6)`` at the
    times ``t (T,)`` with the TCP at ``tcp_pos (T, 3)``, from ``state0`` (what ``step`` gave in the
    rollout, when the log holds every tick)."""
    def body(s, x):
        s, f, intent = step(params, s, *x)
        return s, (f, intent)
    return jax.lax.scan(body, state0, (jnp.asarray(t), jnp.asarray(tcp_pos)))[1]


def joint_torque(params: OperatorParams, q, force) -> jnp.ndarray:
    """``(7,)`` generalized force on the FR3's joints of ``force (3,)`` [N] at the operator's contact
    point, for joint angles ``q (7,)`` (the arm's base at the world origin)."""
    J, _ = dh_kin.point_jacobian(robots.FR3_DH, q, params.link, params.point)
    return J.T @ force


def contact_point(params: OperatorParams, q) -> jnp.ndarray:
    """``(3,)`` world position of the operator's hand on the arm at joint angles ``q (7,)``."""
    return dh_kin.point_jacobian(robots.FR3_DH, q, params.link, params.point)[1]


# ------------------------------------------------------------------------------------------------
# Guiding a moving skill: pushes that hold the TCP at a level for a while
# ------------------------------------------------------------------------------------------------
@struct.dataclass
class GuideParams:
    """A person correcting a moving skill with ``P`` pushes (one world; leading ``(P,)`` per field).

    Push ``p`` presses link ``link[p]`` (1-7) at ``point[p] (3,)`` (that link's DH frame) along
    ``direction[p] (3,)`` (world, unit) from ``t_start[p]`` to ``t_end[p]`` [s], rising to ``force[p]``
    [N] over ``ramp_s[p]`` and letting go over as long after ``t_end``, with tremor as
    :class:`OperatorParams`. It leads the TCP along a path: the person's aim moves from
    ``level_from[p]`` to ``level[p]`` [m] (the TCP's coordinate along ``direction``; e.g. up to the
    height that clears an obstacle, over to the moved station's x) at a steady pace over the
    ``lead_s[p]`` seconds after ``t_start``, and the force falls to zero over the last ``EASE_M`` before
    the TCP reaches the aim, so the person leans in while the robot is short of where it should be
    and eases off once it is there. Moving the robot along, not only holding it, is what puts
    energy into a tank (eq. 2)."""

    link: jnp.ndarray
    point: jnp.ndarray
    direction: jnp.ndarray
    level_from: jnp.ndarray
    level: jnp.ndarray
    force: jnp.ndarray
    t_start: jnp.ndarray
    t_end: jnp.ndarray
    lead_s: jnp.ndarray
    ramp_s: jnp.ndarray
    tremor: jnp.ndarray
    tremor_hz: jnp.ndarray
    tremor_phase: jnp.ndarray


@dataclasses.dataclass(frozen=True)
class PushPlan:
    """What one push of a :class:`GuideParams` aims at, and the ranges its operators are drawn from
    (uniform): ``direction (3,)`` world; ``level_from`` and ``level`` [m] along it (pairs: ranges); ``t_start``,
    ``t_end``, ``lead_s``, ``ramp_s`` [s]; ``force`` [N]; ``links`` the person may touch."""

    direction: tuple[float, float, float]
    level_from: tuple[float, float]
    level: tuple[float, float]
    t_start: tuple[float, float]
    t_end: tuple[float, float]
    lead_s: tuple[float, float] = (0.5, 1.0)
    force: tuple[float, float] = (20.0, 40.0)
    ramp_s: tuple[float, float] = (0.2, 0.4)
    links: tuple[int, ...] = TOUCHABLE_LINKS


def sample_guides(key, n: int, plans, level_offset=None, tremor=(0.02, 0.08), tremor_hz=(8.0, 12.0)) -> GuideParams:
    """``n`` operators (leading ``(n, P)``) with one push per :class:`PushPlan` in ``plans``.

    Args:
      level_offset: optional ``(n, P)`` [m] added to each drawn final level (a per-world target,
        e.g. a station moved by a per-world amount).

    Raises:
      ValueError: an empty ``plans``, a zero direction, a link outside 1-7 or a range with lo > hi.
    """
    import numpy as np
    if not plans:
        raise ValueError("sample_guides needs at least one PushPlan")
    per = []
    for i, pl in enumerate(plans):
        d = np.asarray(pl.direction, float)
        if d.shape != (3,) or not np.linalg.norm(d) > 0:
            raise ValueError(f"PushPlan {i}: direction must be a non-zero (3,) vector, got {pl.direction!r}")
        if not pl.links or not all(1 <= int(k) <= len(robots.FR3_DH) for k in pl.links):
            raise ValueError(f"PushPlan {i}: links must be FR3 links 1..{len(robots.FR3_DH)}, got {pl.links}")
        for name in ("level_from", "level", "t_start", "t_end", "lead_s", "force", "ramp_s"):
            lo, hi = getattr(pl, name)
            if lo > hi:
                raise ValueError(f"PushPlan {i}: {name} range must have lo <= hi, got ({lo}, {hi})")
        ks = jax.random.split(jax.random.fold_in(key, i), 13)
        u = lambda k, lo_hi: jax.random.uniform(k, (n,), minval=lo_hi[0], maxval=lo_hi[1])
        link = jnp.asarray(pl.links, jnp.int32)[jax.random.randint(ks[0], (n,), 0, len(pl.links))]
        per.append(GuideParams(
            link=link, point=jax.vmap(_surface_point)(link, jax.random.uniform(ks[1], (n,)), jax.random.uniform(ks[2], (n,))),
            direction=jnp.broadcast_to(jnp.asarray(d / np.linalg.norm(d), jnp.float32), (n, 3)),
            level_from=u(ks[11], pl.level_from), level=u(ks[3], pl.level), force=u(ks[4], pl.force), t_start=u(ks[5], pl.t_start), t_end=u(ks[6], pl.t_end),
            lead_s=u(ks[12], pl.lead_s),
            ramp_s=u(ks[7], pl.ramp_s), tremor=u(ks[8], tremor), tremor_hz=u(ks[9], tremor_hz),
            tremor_phase=u(ks[10], (0.0, 2 * math.pi))))
    g = jax.tree_util.tree_map(lambda *x: jnp.stack(x, axis=1), *per)
    if level_offset is not None:
        g = g.replace(level=g.level + jnp.asarray(level_offset, jnp.float32))
    return g


NEVER_S = 1e6     # s: the start of a push that never comes (finite, so the pace stays finite)


def no_guides(n: int, n_pushes: int = 1) -> GuideParams:
    """``n`` worlds without a person: ``n_pushes`` pushes of zero force (the same pytree shape as
    :func:`sample_guides`, so runs with and without an operator share one compiled rollout)."""
    z = jnp.zeros((n, n_pushes), jnp.float32)
    return GuideParams(link=jnp.full((n, n_pushes), 7, jnp.int32), point=jnp.zeros((n, n_pushes, 3), jnp.float32),
                       direction=jnp.zeros((n, n_pushes, 3), jnp.float32).at[..., 2].set(1.0), level_from=z, level=z, force=z,
                       t_start=z + NEVER_S, t_end=z + NEVER_S, lead_s=z + 1.0, ramp_s=z + 0.3, tremor=z, tremor_hz=z + 10.0, tremor_phase=z)


def guide_step(params: GuideParams, t, tcp_pos):
    """The pushes at time ``t`` [s] with the TCP at ``tcp_pos (3,)``: ``force (P, 3)`` [N] (world)
    and ``intent (6,)`` bool (a translational DoF is meant while a push with at least
    ``INTENT_SHARE`` of its direction on it is above ``INTENT_LEVEL`` of its plateau; rotations never)."""
    p = params
    rise = _min_jerk((t - p.t_start) / p.ramp_s)
    fall = 1.0 - _min_jerk((t - p.t_end) / p.ramp_s)
    envelope = rise * fall
    pace = jnp.clip((t - p.t_start) / jnp.maximum(p.lead_s, 1e-3), 0.0, 1.0)
    aim = p.level_from + pace * (p.level - p.level_from)
    ease = jnp.clip((aim - tcp_pos @ p.direction.T) / EASE_M, 0.0, 1.0)
    shake = 1.0 + p.tremor * jnp.sin(2.0 * jnp.pi * p.tremor_hz * t + p.tremor_phase)
    force = (p.force * envelope * ease * shake)[:, None] * p.direction
    meant = (envelope >= INTENT_LEVEL)[:, None] & (jnp.abs(p.direction) >= INTENT_SHARE) & (p.force > 0)[:, None]
    return force, jnp.concatenate([jnp.any(meant, axis=0), jnp.zeros(3, bool)])


def guide_joint_torque(params: GuideParams, q, force) -> jnp.ndarray:
    """``(7,)`` generalized force on the FR3's joints of the pushes ``force (P, 3)`` [N] at their
    contact points, for joint angles ``q (7,)`` (the arm's base at the world origin)."""
    J = jax.vmap(lambda link, point: dh_kin.point_jacobian(robots.FR3_DH, q, link, point)[0])(params.link, params.point)
    return jnp.einsum("pij,pi->j", J, force)
