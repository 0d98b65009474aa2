"""Assembly stage policy of uMPC-ART (Algorithm 2) as a pure, scan-able state machine.

Stages (``Stage``): ALIGN (alignment wDMP) -> EXPLORE (jiggling about the estimated goal
direction, eq. 10) -> DETECT (logistic jiggling along the assembly axis, eq. 12, while the
DDVFA output is watched) -> INSERT (insertion wDMP) -> DONE. If DETECT ends without a confirmed
alignment, the policy retrieves: RETREAT (back off along ``-n_d``) and redoes steps 1-3; after
``max_retries`` failed attempts (1 in the paper) it goes to ABORT. DONE holds the insertion's end,
ABORT the pose measured when it began (the robot stops where it is).

Per control tick, :func:`step` takes the (median-filtered) DDVFA label and the measured EE pose
and returns the stage references for the AMPC: the pose reference, the stage wrench
``lambda_stage`` (wDMP wrench, or the exploration/alignment force at the TCP)
and the assembly axis. It is ``lax.scan``-able and vmappable over worlds.

Reconstructions (Algorithm 2 gives no numbers; all configurable): a stage wDMP ends when its
time reaches ``dmp_end * tau``; alignment is confirmed after ``n_confirm`` consecutive frames
with an "aligned" label (any label >= 0 when ``aligned_label < 0``, i.e. the paper's mode where
ART learned only the aligned pattern; else that label); exploration and detection last
``explore_duration`` / ``detect_duration`` s; the retreat moves ``retreat_distance`` m along
``-n_d`` in ``retreat_duration`` s (linear in time). During EXPLORE/DETECT/RETREAT the pose
reference is the pose held at the end of the alignment wDMP (offset by the retreat; from DETECT
on, moved across ``n_d`` to where the exploration left the EE, so a peg that found the hole is
checked, and inserted, where it is, not pressed against the wall toward the estimated goal), and the
stage wrench is the alignment wDMP's last wrench plus the jiggling force; during EXPLORE it also
presses ``explore_press`` N along ``n_d`` (a reconstruction: an operator's alignment ends pressing
the part onto the mating surface, a scripted one that enters the hole cleanly ends at 0 N, and a
zero-mean jiggle alone does not search a surface it is not pushed onto).

Every stage force acts at the TCP: the wrench is ``[F, 0]``. The paper's torque ``r_EE x F``
(Sec. 3.2, with ``r_EE`` the EE position from forward kinematics) is the same force referred to
the base origin, the reference point of a spatial (world-frame) Jacobian; our controllers map
wrenches through the TCP Jacobian, where that torque would be a spurious moment of up to
``|r_EE| |F|`` (about 3 Nm for the 6 N jiggle at 0.5 m).

Baselines without an alignment check (``check_alignment=False``: CIC, MPC, MPVIC of uMPC-ART Sec. 4) go from
EXPLORE to INSERT when ``explore_duration`` ends (0: straight from the alignment wDMP). With
``insert_offset`` given, the insertion wDMP's goal is the pose where the insertion starts plus that
offset (the demonstration's insertion displacement), so an insertion found off the estimated goal
by the exploration goes down where it was found; else it is the learned goal.
"""
from __future__ import annotations

import enum

import jax
import jax.numpy as jnp
from flax import struct

from cmpjax._checks import trailing
from cmpjax.control import exploration
from cmpjax.primitives import cartesian_dmp as cdmp
from cmpjax.primitives import wrench_dmp


class Stage(enum.IntEnum):
    ALIGN = 0
    EXPLORE = 1
    DETECT = 2
    INSERT = 3
    DONE = 4
    ABORT = 5
    RETREAT = 6


@struct.dataclass
class Params:
    """Policy configuration (pytree; ``dmp_config`` static).

    Attributes:
      dmp_config: shared :class:`cartesian_dmp.CartesianDMPConfig` of both stage wDMPs.
      align, insert: stage :class:`wrench_dmp.WDMPParams` (same ``n_basis``).
      p_goal: ``(3,)`` estimated goal position (e.g. hole centre), m (eq. 11).
      n_d: ``(3,)`` unit assembly axis (eq. 12).
      dt: control period, s (static).
      explore: :class:`exploration.ExplorationParams`; detect: :class:`exploration.AlignmentCheckParams`.
    """

    dmp_config: cdmp.CartesianDMPConfig = struct.field(pytree_node=False)
    align: wrench_dmp.WDMPParams
    insert: wrench_dmp.WDMPParams
    p_goal: jnp.ndarray
    n_d: jnp.ndarray
    dt: float = struct.field(pytree_node=False)
    explore: exploration.ExplorationParams = struct.field(default_factory=exploration.ExplorationParams)
    detect: exploration.AlignmentCheckParams = struct.field(default_factory=exploration.AlignmentCheckParams)
    dmp_end: float = 1.0
    explore_duration: float = 2.0
    detect_duration: float = 2.0
    n_confirm: int = 10
    aligned_label: int = -1
    max_retries: int = 1
    retreat_distance: float = 0.01
    retreat_duration: float = 1.0
    explore_press: float = 0.0
    check_alignment: bool = True
    insert_offset: jnp.ndarray | None = None


@struct.dataclass
class State:
    """``stage`` int32, ``t_stage`` s in the stage, ``t`` s since start, ``attempt`` (0 = first),
    ``n_aligned`` consecutive aligned frames, ``dmp`` the active stage wDMP state, the held
    pose/wrench ``p_hold (3,), q_hold (4,), w_hold (6,)`` and the insertion wDMP's goal
    ``insert_goal (3,)`` (set when the insertion starts, see ``Params.insert_offset``)."""

    stage: jnp.ndarray
    t_stage: jnp.ndarray
    t: jnp.ndarray
    attempt: jnp.ndarray
    n_aligned: jnp.ndarray
    dmp: wrench_dmp.WDMPState
    p_hold: jnp.ndarray
    q_hold: jnp.ndarray
    w_hold: jnp.ndarray
    insert_goal: jnp.ndarray


@struct.dataclass
class Inputs:
    """One control tick's inputs: ``label`` int, the median-filtered DDVFA category (-1 = mismatch);
    ``p_ee (3,)``, ``q_ee (4,)`` the measured EE pose (where a retry's or the insertion's wDMP starts)."""

    label: jnp.ndarray
    p_ee: jnp.ndarray
    q_ee: jnp.ndarray


@struct.dataclass
class Outputs:
    """AMPC references of this tick: ``p_ref (3,)``, ``q_ref (4,)`` wxyz, ``wrench (6,)`` the stage
    wrench lambda_stage (N, Nm), ``n_d (3,)``, ``stage`` int32, ``transition`` bool (stage changed)."""

    p_ref: jnp.ndarray
    q_ref: jnp.ndarray
    wrench: jnp.ndarray
    n_d: jnp.ndarray
    stage: jnp.ndarray
    transition: jnp.ndarray


def _where(c, a, b):
    return jax.tree.map(lambda x, y: jnp.where(c, x, y), a, b)


def _with_goal(w: wrench_dmp.WDMPParams, goal) -> wrench_dmp.WDMPParams:
    return w.replace(pose=w.pose.replace(position=w.pose.position.replace(goal=goal)))


def init(params: Params, p0, q0, wrench0=None) -> State:
    """Start the alignment wDMP at the measured EE pose ``p0 (3,), q0 (4,)``."""
    p0, q0 = trailing("p0", p0, (3,)), trailing("q0", q0, (4,))
    w0 = jnp.zeros(6, p0.dtype) if wrench0 is None else trailing("wrench0", wrench0, (6,))
    d = wrench_dmp.init(params.dmp_config, params.align, p0, q0, w0)
    z = jnp.zeros((), jnp.int32)
    return State(stage=jnp.asarray(Stage.ALIGN, jnp.int32), t_stage=jnp.zeros((), p0.dtype),
                       t=jnp.zeros((), p0.dtype), attempt=z, n_aligned=z, dmp=d, p_hold=d.pose.p,
                       q_hold=d.pose.q, w_hold=d.wrench.y, insert_goal=params.insert.pose.position.goal)


def is_aligned(params: Params, label) -> jnp.ndarray:
    """Whether a (filtered) DDVFA label means ALIGNED."""
    label = jnp.asarray(label)
    return jnp.where(params.aligned_label < 0, label >= 0, label == params.aligned_label)


def step(params: Params, state: State, inputs: Inputs) -> tuple[State, Outputs]:
    """Advance the policy by one control tick of ``params.dt`` s."""
    label, dt = inputs.label, params.dt
    p_ee, q_ee = trailing("p_ee", inputs.p_ee, (3,)), trailing("q_ee", inputs.q_ee, (4,))
    S = state.stage
    cfg = params.dmp_config
    t_st = state.t_stage + dt

    # Active wDMP (ALIGN or INSERT) advances; others keep it frozen.
    insert = _with_goal(params.insert, state.insert_goal)
    dmp_params = _where(S == Stage.INSERT, insert, params.align)
    dmp_new, (p_dmp, q_dmp, w_dmp) = wrench_dmp.step(cfg, dmp_params, state.dmp, dt)
    running = (S == Stage.ALIGN) | (S == Stage.INSERT)
    dmp_state = _where(running, dmp_new, state.dmp)
    dmp_done = dmp_new.pose.t >= params.dmp_end * dmp_params.pose.position.tau

    aligned = is_aligned(params, label)
    n_al = jnp.where((S == Stage.DETECT) & aligned, state.n_aligned + 1, 0)

    confirm = (S == Stage.DETECT) & (n_al >= params.n_confirm)
    detect_timeout = (S == Stage.DETECT) & ~confirm & (t_st >= params.detect_duration)
    retry = detect_timeout & (state.attempt < params.max_retries)
    retreat_done = (S == Stage.RETREAT) & (t_st >= params.retreat_duration)

    nxt = S
    nxt = jnp.where((S == Stage.ALIGN) & dmp_done, Stage.EXPLORE, nxt)
    explored = (S == Stage.EXPLORE) & (t_st >= params.explore_duration)
    nxt = jnp.where(explored, jnp.where(params.check_alignment, Stage.DETECT, Stage.INSERT), nxt)
    nxt = jnp.where(confirm, Stage.INSERT, nxt)
    nxt = jnp.where(detect_timeout, jnp.where(retry, Stage.RETREAT, Stage.ABORT), nxt)
    nxt = jnp.where(retreat_done, Stage.ALIGN, nxt)
    nxt = jnp.where((S == Stage.INSERT) & dmp_done, Stage.DONE, nxt)
    nxt = nxt.astype(jnp.int32)
    changed = nxt != S

    # Pose/wrench held after the alignment wDMP (and at DONE after insertion).
    end_dmp = (S == Stage.ALIGN) & dmp_done | (S == Stage.INSERT) & dmp_done
    p_hold = jnp.where(end_dmp, p_dmp, state.p_hold)
    q_hold = jnp.where(end_dmp, q_dmp, state.q_hold)
    w_hold = jnp.where(end_dmp, w_dmp, state.w_hold)

    # Start a new wDMP on entering ALIGN (retry) or INSERT, from the measured pose.
    w_start = jnp.where(nxt == Stage.INSERT, w_hold, state.w_hold)
    enter_insert = changed & (nxt == Stage.INSERT)
    insert_goal = state.insert_goal if params.insert_offset is None else jnp.where(
        enter_insert, p_ee + params.insert_offset, state.insert_goal)
    start_params = _where(nxt == Stage.INSERT, _with_goal(params.insert, insert_goal), params.align)
    fresh = wrench_dmp.init(cfg, start_params, p_ee, q_ee, w_start)
    enter_dmp = changed & ((nxt == Stage.ALIGN) | (nxt == Stage.INSERT))
    dmp_state = _where(enter_dmp, fresh, dmp_state)

    # References of the current stage S (this tick).
    t_abs = state.t + dt
    n_d = params.n_d
    f_exp = exploration.exploration_force(params.explore, state.t_stage, params.p_goal, p_ee) + params.explore_press * n_d
    f_det = exploration.alignment_force(params.detect, state.t_stage, n_d)
    f = jnp.where(S == Stage.EXPLORE, 1.0, 0.0) * f_exp + jnp.where(S == Stage.DETECT, 1.0, 0.0) * f_det
    w_jiggle = exploration.contact_wrench(jnp.zeros_like(p_ee), f)     # a force at the TCP (module docstring)
    frac = jnp.clip(state.t_stage / params.retreat_duration, 0.0, 1.0)
    p_retreat = state.p_hold - params.retreat_distance * frac * n_d
    in_dmp = running
    p_ref = jnp.where(in_dmp, p_dmp, jnp.where(S == Stage.RETREAT, p_retreat, state.p_hold))
    q_ref = jnp.where(in_dmp, q_dmp, state.q_hold)
    w_ref = jnp.where(in_dmp, w_dmp, state.w_hold + w_jiggle)
    # After a retreat the hold pose is the retreated pose; the check starts where the exploration
    # left the EE across the axis (the misalignment it resolved), at the held depth along it.
    p_hold = jnp.where(retreat_done, p_retreat, p_hold)
    across = jnp.eye(3) - jnp.outer(n_d, n_d)
    p_hold = jnp.where(changed & (nxt == Stage.DETECT), p_hold + across @ (p_ee - p_hold), p_hold)
    # ABORT stops where the EE is: holding the alignment's end instead lifted a part that the check
    # had pushed into its mate back out (docs/results/umpc_art_assembly.md).
    enter_abort = changed & (nxt == Stage.ABORT)
    p_hold = jnp.where(enter_abort, p_ee, p_hold)
    q_hold = jnp.where(enter_abort, q_ee, q_hold)

    new = State(stage=nxt, t_stage=jnp.where(changed, 0.0, t_st).astype(state.t_stage.dtype), t=t_abs,
                      attempt=state.attempt + retry.astype(jnp.int32), n_aligned=jnp.where(changed, 0, n_al),
                      dmp=dmp_state, p_hold=p_hold, q_hold=q_hold, w_hold=w_hold, insert_goal=insert_goal)
    return new, Outputs(p_ref=p_ref, q_ref=q_ref, wrench=w_ref, n_d=n_d, stage=S, transition=changed)
