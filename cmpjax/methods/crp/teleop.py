"""The scripted teleoperator: a person's closing intent, and the grip they settle on by feel.

CRP's demonstrations come from a person teleoperating the hand with a glove (Sec. A.1-A.2). We
model the two signals the paper separates:

* **intent** (the glove): the hand closes towards a fist from ``close_start`` over ``close_time``
  (per finger a little more or less, :data:`cmpjax.sim.hand.Q_FIST`), and the arm lifts by
  ``lift_height`` from ``lift_start`` over ``lift_time``. Its frame-to-frame change is the intent
  velocity of CRP eq. 1 (our reading: the intent is the person's own hand, the label below the
  command they settle on).
* **the regularised command** (CRP eq. 6's ``q_cmd``, the action label): a person feels the grip
  (here: the larger pad force, ``delay`` ticks late) and slows, stops or backs off the closure so
  the force settles at their target: they follow the glove until they feel contact (a felt force
  above ``contact`` of the target), then close or open slowly towards the target. The target lies between what holds the object and what
  crushes it, ``sqrt(F_hold * F_crush)`` with ``F_hold = safety * m g / (2 mu) + margin``, scaled by a
  per-person factor; ``m`` is the object's mass now (the person sees the water being poured). The
  closure in contact follows ``dc/dt = clip(gain (F* - F) / F*, -max_rate, max_rate)``, never past
  the glove.

Human-like variation: every episode draws its timing, per-finger closure, force scale and delay;
a small tremor is added to the command. Everything is numpy on ``(B, ...)`` batches: the person is
outside the jitted policy.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from cmpjax.methods.crp.config import OperatorConfig
from cmpjax.sim import hand

G = 9.81


@dataclasses.dataclass
class Intent:
    """One batch's sampled intents: ``(B,)`` times [s], ``finger (B, 4)``, ``force_scale (B,)``,
    ``delay (B,)`` ticks."""
    close_start: np.ndarray
    close_time: np.ndarray
    lift_start: np.ndarray
    finger: np.ndarray
    force_scale: np.ndarray
    delay: np.ndarray


def sample_intent(p: OperatorConfig, rng: np.random.Generator, B: int) -> Intent:
    u = lambda r: rng.uniform(r[0], r[1], B)
    return Intent(close_start=u(p.close_start), close_time=u(p.close_time), lift_start=u(p.lift_start),
                  finger=rng.uniform(1 - p.finger_spread, 1 + p.finger_spread, (B, len(hand.FINGERS))),
                  force_scale=np.exp(p.force_spread * rng.standard_normal(B)),
                  delay=rng.integers(p.delay_ticks[0], p.delay_ticks[1] + 1, B))


def closure(intent: Intent, t: float) -> np.ndarray:
    """The glove's closure in [0, 1] at time ``t``: ``(B,)``."""
    return np.clip((t - intent.close_start) / intent.close_time, 0.0, 1.0)


def lift(p: OperatorConfig, intent: Intent, t: float) -> np.ndarray:
    """The glove's lift [m] at ``t``: ``(B,)``, a smooth ramp."""
    s = np.clip((t - intent.lift_start) / p.lift_time, 0.0, 1.0)
    return p.lift_height * s * s * (3 - 2 * s)


def hand_pose(intent: Intent, c: np.ndarray) -> np.ndarray:
    """The 16 hand joints at closure ``c (B,)``: ``(B, 16)``, each finger scaled by its factor."""
    f = np.repeat(intent.finger, len(hand.FINGER_JOINTS), axis=1)
    return np.clip(c[:, None] * f, 0.0, 1.0) * hand.Q_FIST[None]


def glove(p: OperatorConfig, intent: Intent, t: float, info: hand.HandInfo) -> np.ndarray:
    """The intent as joint targets ``(B, n)`` (the arm's lift, then the hand), CRP eq. 1's ``q_cmd``."""
    return np.concatenate([info.arm_ref(lift(p, intent, t)), hand_pose(intent, closure(intent, t))], axis=1)


def force_target(p: OperatorConfig, intent: Intent, mass: np.ndarray, friction: np.ndarray,
                 crush_force: np.ndarray) -> np.ndarray:
    """The pad force the person aims for [N], ``(B,)`` (module docstring)."""
    hold = p.safety * np.asarray(mass) * G / (2.0 * np.asarray(friction)) + p.margin_n
    return np.sqrt(hold * np.asarray(crush_force)) * intent.force_scale


@dataclasses.dataclass
class OperatorState:
    c: np.ndarray              # (B,) commanded closure
    felt: np.ndarray           # (B, D) recent pad forces, newest last
    touched: np.ndarray        # (B,) bool: contact felt once (regulating since)


class Teleoperator:
    """The demonstrator as a batched controller (``init`` / ``step``, see ``crp.episodes``).

    Args:
      p: operator ranges.  intent: the batch's sampled intents.  worlds: the batch's
        ``crp.episodes.Worlds`` (the person knows each object's mass, friction and crush force).
      info: the hand (where the arm's and the hand's joints lie in a command).
      regulate: False gives the raw glove (no feel).
    """

    def __init__(self, p: OperatorConfig, intent: Intent, worlds, info: hand.HandInfo, dt: float,
                 rng: np.random.Generator, regulate: bool = True):
        self.p, self.intent, self.worlds, self.info = p, intent, worlds, info
        self.dt, self.rng, self.regulate = dt, rng, regulate
        self.friction = worlds.object_attr("friction")

    def init(self, B: int) -> OperatorState:
        return OperatorState(c=np.zeros(B), felt=np.zeros((B, int(self.intent.delay.max()) + 1)),
                             touched=np.zeros(B, bool))

    def step(self, st: OperatorState, t: float, obs, current) -> tuple[OperatorState, np.ndarray]:
        felt = np.concatenate([st.felt[:, 1:], obs.pad_force.max(axis=1, keepdims=True)], axis=1)
        F = felt[np.arange(felt.shape[0]), -1 - self.intent.delay]
        c_glove = closure(self.intent, t + self.dt)
        touched = st.touched
        if self.regulate:
            F_star = force_target(self.p, self.intent, self.worlds.mass(t), self.friction, self.worlds.crush_force(t))
            touched = touched | (F > self.p.contact * F_star)
            rate = np.clip(self.p.gain * (F_star - F) / F_star, -self.p.max_rate, self.p.max_rate)
            c = np.where(touched, np.clip(st.c + rate * self.dt, 0.0, c_glove), c_glove)
        else:
            c = c_glove
        h = hand_pose(self.intent, c)
        h += self.p.tremor * self.rng.standard_normal(h.shape) * (c[:, None] > 0)
        cmd = np.concatenate([self.info.arm_ref(lift(self.p, self.intent, t + self.dt)), h], axis=1)
        return OperatorState(c=c, felt=felt, touched=touched), cmd
