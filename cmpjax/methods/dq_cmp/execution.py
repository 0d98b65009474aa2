"""DQ-CMP's closed loop (DQ-CMP Sec. IV-E): the DQ-DMP integrated online, its wrench primitive read
at the same phase as feed-forward, and the screw-error Cartesian impedance (eqs. 7-11, 17-19).

One world's executor state carries the DQ-DMP state (started at the world's own initial pose), the
world's wrench-primitive weights ``(6, N)`` (GP-predicted for DQ-CMP, zeros for the DQ-DMP
baseline) and its stiffness ``k_w``. Every control tick the reference is the DQ-DMP pose, the
stiffness ``K_w = k_w I_6`` (N/m and Nm/rad), the desired twist the DQ-DMP's (or zero, eq. 18 as
printed: :class:`Skill`) and the feed-forward ``-f_f(s)``: the wrench primitive encodes the *sensed* wrench, the environment's on
the robot, so the robot must apply its opposite. A non-finite feed-forward is dropped (zero) and
the impedance law holds a safe torque on any non-finite input.

Arms: a skill carries one DQ-DMP per arm (``params`` with a leading ``(A,)``; the bimanual foam
task has two, the shoe one), and so does each world's state; every arm runs the same law on its
own primitive, wrench primitive and TCP, at the world's one ``k_w``. A one-arm task's references
have no arm axis, as the rollout expects.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from cmpjax.control import impedance, screw_impedance
from cmpjax.geometry import dual_quaternion as dq
from cmpjax.geometry import quaternion
from cmpjax.primitives import dq_dmp, wrench_primitive
from cmpjax.sim import rollout


@struct.dataclass
class Skill:
    """The learned motion shared by every world: DQ-DMP hyperparameters (static) and one arm's
    parameters per arm (``params`` arrays with a leading ``(A,)``).

    ``dt`` (static): the control period [s] the DQ-DMP is integrated over per tick.
    ``feed_twist`` (static): damp the velocity error against the DQ-DMP's own twist, ``D_w (v_d - J qd)``.
    Eq. 18 as printed damps ``J qd`` against zero (``feed_twist=False``): the damping then drags
    against the primitive's own motion, a force the recorded wrench cannot contain, so at low
    stiffness the execution lags the phase its feed-forward is indexed by (docs/results/dq_cmp_shoe.md)."""
    config: dq_dmp.DQDMPConfig
    params: dq_dmp.DQDMPParams
    dt: float = struct.field(pytree_node=False, default=0.002)
    feed_twist: bool = struct.field(pytree_node=False, default=False)


@struct.dataclass
class ExecutorState:
    """One world: ``dmp`` (DQDMPState, leading ``(A,)``), ``weights (A, 6, N)`` feed-forward wrench
    primitives [N, Nm], ``k_w ()`` stiffness."""
    dmp: dq_dmp.DQDMPState
    weights: jnp.ndarray
    k_w: jnp.ndarray


def init_states(skill: Skill, x0, weights, k_w) -> ExecutorState:
    """Batched executor states: start poses ``x0 (B, A, 8)``, weights ``(B, A, 6, N)``, stiffness ``k_w (B,)``."""
    dmp = jax.vmap(lambda p, x: dq_dmp.init(skill.config, p, x), in_axes=(0, 1), out_axes=1)(skill.params, x0)
    return ExecutorState(dmp=dmp, weights=jnp.asarray(weights, jnp.float32), k_w=jnp.asarray(k_w, jnp.float32))


def feed_forward(skill: Skill, weights, t) -> jnp.ndarray:
    """(6,) wrench the robot applies at time ``t`` [s]: ``-f_f(s(t))`` (eqs. 11, 17)."""
    f = wrench_primitive.evaluate(skill.config.rbf, weights, jnp.reshape(t, (1,)), skill.params.tau)[0]
    return jnp.where(jnp.all(jnp.isfinite(f)), -f, 0.0)


def _arm_step(skill: Skill, params, dmp, weights, k_w):
    """One arm: the impedance reference at its DQ-DMP pose, and its DQ-DMP one control period on."""
    arm = skill.replace(params=params)
    pos, quat = dq.to_pose(dmp.x)
    k = k_w * jnp.eye(3)
    vel = None
    if skill.feed_twist:   # body twist [v, omega] of the DMP -> world frame
        vel = jnp.concatenate([quaternion.rotate(quat, dmp.twist[:3]), quaternion.rotate(quat, dmp.twist[3:])])
    ref = impedance.impedance_ref(pos, quat, k, k, vel=vel, wrench_ff=feed_forward(arm, weights, dmp.t))
    return dq_dmp.step(skill.config, params, dmp, skill.dt)[0], ref


def executor_step(skill: Skill, es: ExecutorState, plan, obs, wrench, t_plan, key):
    """Rollout executor (``sim.rollout.ParamFn(executor_step, skill)``): every arm's DQ-DMP pose now,
    then one control period of DQ-DMP integration. Logs the phase time ``aux["t_dmp"]``."""
    dmp, ref = jax.vmap(lambda p, d, w: _arm_step(skill, p, d, w, es.k_w))(skill.params, es.dmp, es.weights)
    if es.weights.shape[0] == 1:      # one arm: the rollout takes an unbatched reference
        ref = jax.tree_util.tree_map(lambda x: x[0], ref)
    return es.replace(dmp=dmp), ref, {"t_dmp": es.dmp.t[0]}


def no_policy(ps, obs, key):
    """DQ-CMP has no replanning: the primitive runs open loop in time, closed loop in force."""
    return ps, ()


def screw_controller(ip, state, ref, tau_prev):
    """Eq. 18 as the rollout's ``controller_fn``: the shared Cartesian impedance on the screw error
    of eq. 19 (damping by ``ip.damping_ratio`` on the task-space inertia, FR3-like torque-rate and
    torque limits, null-space posture ``ip.q_null``)."""
    return impedance.impedance_torque(ip, state, ref, tau_prev, pose_error_fn=screw_impedance.screw_pose_error)


def run(backend, task, physics, skill: Skill, x0, weights, k_w, *, key, duration_s: float, log_every: int,
        damping_ratio: float = 1.0, progress=None, log_qpos: bool = False) -> rollout.RolloutResult:
    """Closed-loop batch: world ``b`` runs every arm's primitive from ``x0[b] (A, 8)`` at stiffness
    ``k_w[b]`` with feed-forward weights ``weights[b] (A, 6, N)`` (zeros: DQ-DMP). Returns the
    rollout result (its robot logs with an arm axis only for ``A > 1``)."""
    ip = impedance.impedance_params_per_arm(task.robot_infos, control_dt=float(task.control_dt),
                                            damping_ratio=float(damping_ratio))
    if abs(skill.dt - task.control_dt) > 1e-12:
        raise ValueError(f"the skill integrates over dt = {skill.dt} s but {task.name} controls every {task.control_dt} s")
    B, A = x0.shape[:2]
    if A != len(task.robot_infos) or skill.params.tau.shape != (A,):
        raise ValueError(f"{task.name} has {len(task.robot_infos)} arm(s); got start poses for {A} and a skill "
                         f"for {skill.params.tau.shape} (x0 must be (B, A, 8))")
    es0 = init_states(skill, x0, weights, k_w)
    return rollout.rollout(backend, task, physics, no_policy, rollout.ParamFn(executor_step, skill), key=key,
                           impedance_params=ip, controller_fn=screw_controller, policy_state0=jnp.zeros((B,)),
                           executor_state0=es0, states_batched=True, duration_s=duration_s,
                           log_every=log_every, progress=progress, log_qpos=log_qpos)


@jax.jit
def screw_rmse(tcp_pos, tcp_quat, ref_pos, ref_quat):
    """RMSE over time of the screw pose error of eq. 19 between the executed TCP and the primitive:
    ``(..., T, 3/4)`` -> ``(total (...), translation part [m] (...), rotation part [rad] (...))``."""
    xi = dq.screw_error(dq.from_pose(tcp_pos, tcp_quat), dq.from_pose(ref_pos, ref_quat))
    rms = lambda v: jnp.sqrt(jnp.mean(jnp.sum(v * v, -1), -1))
    return rms(xi), rms(xi[..., :3]), rms(xi[..., 3:])
