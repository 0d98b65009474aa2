"""Cartesian impedance control, a pure function of (params, robot state, reference).

    tau = J^T (K e + D edot + F_ff) + N^T (K_n (q_n - q) - D_n qd) + bias

with ``K = blockdiag(K_pos, K_rot)`` (full 3x3 SPD blocks, GIPD's K_i is ``K_pos``), the pose error
``e = [p_ref - p, log(q_ref q^-1)]`` (world frame; ``quaternion.log_at``), ``edot = v_ref - J qd``,
damping from a damping ratio by double diagonalization with the task-space inertia
``Lambda = (J M^-1 J^T)^-1`` (``D = 2 zeta sqrt(k m)`` on every eigen-direction; ``cartesian_damping``), a
null-space posture torque through ``N^T = I - J^T (J J^T + lambda^2 I)^-1 J`` (zero for the 6-DoF
tool), Coriolis/gravity compensation ``bias`` (``RobotState.bias``), then rate and torque limits.

Input handling (documented per standard): ``K_pos``/``K_rot`` are symmetrised (``(K + K^T) / 2``);
SPD-ness is the caller's job (``geometry.spd.project_spd``). The reference quaternion is normalised
(``quaternion.log_at`` does). Any non-finite value in the state or reference gives the safe-hold
torque ``bias - hold_damping * qd`` (zero if the state itself is non-finite), never NaN.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from cmpjax._checks import trailing
from cmpjax.geometry import cholesky, quaternion, spd
from cmpjax.control.robot_state import RobotState


@struct.dataclass
class ImpedanceParams:
    """Controller hyperparameters (a pytree, so sweeps can vmap them). n = robot dofs.

    Attributes:
      tau_max: (n,) torque limits [Nm or N] (symmetric).
      dtau_max: (n,) torque rate limits [Nm/s]; ``inf`` disables. Needs ``tau_prev``.
      control_dt: () control period [s] (for the rate limit).
      damping_ratio: () zeta of the Cartesian damping (1 = critical on decoupled axes).
      q_null: (n,) null-space posture [rad].
      null_stiffness: () K_n [Nm/rad];  null_damping: () D_n [Nm s/rad].
      bias_comp: () scale of the Coriolis/gravity compensation (1 = full).
      jac_damping: () lambda of the damped pseudo-inverses (null space, task inertia).
      hold_damping: () joint damping of the safe-hold torque [Nm s/rad].
    """

    tau_max: jnp.ndarray
    dtau_max: jnp.ndarray
    control_dt: jnp.ndarray
    damping_ratio: jnp.ndarray
    q_null: jnp.ndarray
    null_stiffness: jnp.ndarray
    null_damping: jnp.ndarray
    bias_comp: jnp.ndarray
    jac_damping: jnp.ndarray
    hold_damping: jnp.ndarray


def impedance_params(robot_info, *, control_dt: float = 0.002, damping_ratio: float = 1.0,
                     null_stiffness: float = 10.0, null_damping: float | None = None,
                     dtau_max: float | None = None, bias_comp: float = 1.0, jac_damping: float = 1e-3,
                     hold_damping: float = 1.0, q_null=None, tau_max=None) -> ImpedanceParams:
    """Default ImpedanceParams for a ``robots.RobotInfo``: its torque limits, posture = ``q_home``,
    ``null_damping = 2 sqrt(null_stiffness)`` unless given, rate limit ``dtau_max`` [Nm/s]
    (default: FR3 1000 Nm/s like libfranka's limit, none for the tool)."""
    n = robot_info.n
    f = jnp.float32
    if dtau_max is None:
        dtau_max = 1000.0 if robot_info.kind == "fr3" else float("inf")
    if null_damping is None:
        null_damping = 2.0 * float(null_stiffness) ** 0.5
    return ImpedanceParams(
        tau_max=jnp.asarray(robot_info.tau_max if tau_max is None else tau_max, f),
        dtau_max=jnp.full((n,), dtau_max, f), control_dt=jnp.asarray(control_dt, f),
        damping_ratio=jnp.asarray(damping_ratio, f),
        q_null=jnp.asarray(robot_info.q_home if q_null is None else q_null, f),
        null_stiffness=jnp.asarray(null_stiffness, f), null_damping=jnp.asarray(null_damping, f),
        bias_comp=jnp.asarray(bias_comp, f), jac_damping=jnp.asarray(jac_damping, f),
        hold_damping=jnp.asarray(hold_damping, f))


def impedance_params_per_arm(robot_infos, **kwargs) -> ImpedanceParams:
    """:func:`impedance_params` of every arm of a scene (``Task.robot_infos``; same ``kwargs`` for
    all): one arm's as they are, several stacked on a leading ``(A,)`` axis (each arm keeps its own
    posture and limits), the form ``sim.rollout`` takes for that scene."""
    per_arm = [impedance_params(info, **kwargs) for info in robot_infos]
    return per_arm[0] if len(per_arm) == 1 else jax.tree_util.tree_map(lambda *x: jnp.stack(x), *per_arm)


@struct.dataclass
class ImpedanceRef:
    """Impedance reference (one world).

    Attributes:
      pos: (3,) desired TCP position [m];  quat: (4,) desired orientation wxyz.
      K_pos: (3, 3) translational stiffness [N/m] (SPD);  K_rot: (3, 3) rotational [Nm/rad].
      vel: (6,) desired TCP twist [m/s, rad/s] (world);  wrench_ff: (6,) feed-forward [N, Nm] that
        the robot applies on the environment at the TCP (world frame).
    """

    pos: jnp.ndarray
    quat: jnp.ndarray
    K_pos: jnp.ndarray
    K_rot: jnp.ndarray
    vel: jnp.ndarray
    wrench_ff: jnp.ndarray


def impedance_ref(pos, quat, K_pos, K_rot, vel=None, wrench_ff=None) -> ImpedanceRef:
    """Build an ImpedanceRef; ``vel``/``wrench_ff`` default to zeros. Scalars K broadcast to ``k I``."""
    pos = trailing("pos", pos, (3,))
    quat = trailing("quat", quat, (4,))
    lead = pos.shape[:-1]
    eye = jnp.eye(3, dtype=pos.dtype)

    def _k(name, K):
        K = jnp.asarray(K, pos.dtype)
        return K[..., None, None] * eye if K.ndim < 2 else trailing(name, K, (3, 3))

    zeros6 = jnp.zeros(lead + (6,), pos.dtype)
    return ImpedanceRef(pos=pos, quat=quat, K_pos=_k("K_pos", K_pos), K_rot=_k("K_rot", K_rot),
                        vel=zeros6 if vel is None else trailing("vel", vel, (6,)),
                        wrench_ff=zeros6 if wrench_ff is None else trailing("wrench_ff", wrench_ff, (6,)))


def pose_error(state: RobotState, ref: ImpedanceRef) -> jnp.ndarray:
    """(..., 6) pose error ``[p_ref - p, log(q_ref q^-1)]`` [m, rad], world frame."""
    return jnp.concatenate([ref.pos - state.tcp_pos, quaternion.log_at(state.tcp_quat, ref.quat)], axis=-1)


def _blockdiag(A, B):
    z = jnp.zeros_like(A)
    return jnp.concatenate([jnp.concatenate([A, z], -1), jnp.concatenate([z, B], -1)], -2)


def _all_finite(tree) -> jnp.ndarray:
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(tree)]))


def _clean(tree):
    return jax.tree_util.tree_map(lambda x: jnp.where(jnp.isfinite(x), x, 0.0), tree)


def task_inertia(state: RobotState, jac_damping) -> jnp.ndarray:
    """(6, 6) task-space inertia ``Lambda = (J M^-1 J^T + lambda^2 I)^-1`` (damped, stays SPD)."""
    J = state.jac
    MinvJt = cholesky.spd_solve(state.mass, J.T)
    A = J @ MinvJt + jac_damping ** 2 * jnp.eye(6, dtype=J.dtype)
    return cholesky.spd_inv(0.5 * (A + A.T))


def _block_damping(K, Lam, damping_ratio):
    """(3, 3) ``D = 2 zeta L sqrtm(L^-1 K L^-T) L^T`` with ``Lam = L L^T`` (double diagonalization)."""
    L = cholesky.cholesky(Lam)
    Linv_K = cholesky.solve_lower(L, K)
    A = cholesky.solve_lower(L, Linv_K.T)
    A = 0.5 * (A + A.T)
    # Jitter keeps round-off from pushing a zero eigenvalue (K = 0 block) below 0 (sqrt -> NaN).
    eps = 10.0 * jnp.finfo(A.dtype).eps
    A = A + (eps * jnp.trace(A) + 1e-30) * jnp.eye(3, dtype=A.dtype)
    return 2.0 * damping_ratio * L @ spd.sqrtm(A) @ L.T


def cartesian_damping(K_pos, K_rot, Lam, damping_ratio) -> jnp.ndarray:
    """(6, 6) damping by damping ratio, blockwise double diagonalization.

    For each block (translation, rotation) with stiffness ``K`` and task inertia block ``Lam``:
    ``D = 2 zeta Q^-T diag(sqrt(k_i)) Q^-1`` where ``Q^T Lam Q = I, Q^T K Q = diag(k_i)`` (Albu-Schaeffer
    et al. 2003), i.e. ``2 zeta sqrt(k m)`` on every generalized eigen-direction. The
    translation-rotation coupling of ``Lam`` is ignored (reconstruction: the usual simplification).
    """
    Lam = 0.5 * (Lam + Lam.T)
    return _blockdiag(_block_damping(K_pos, Lam[:3, :3], damping_ratio),
                      _block_damping(K_rot, Lam[3:, 3:], damping_ratio))


def impedance_torque(params: ImpedanceParams, state: RobotState, ref: ImpedanceRef, tau_prev=None,
                     pose_error_fn=pose_error) -> jnp.ndarray:
    """Cartesian impedance torque (n,) for ONE world (vmap for a batch); see module docstring.

    Args:
      params: ImpedanceParams.  state: RobotState (jac (6, n), mass (n, n), bias (n,), q, qd (n,)).
      ref: ImpedanceRef.  tau_prev: (n,) last commanded torque for the rate limit, or None (no rate
        limit). Limits: ``|tau - tau_prev| <= dtau_max * control_dt``, then ``|tau| <= tau_max``.
      pose_error_fn: ``(state, ref) -> e (6,)`` world-frame pose error ``[translation; rotation]``;
        default :func:`pose_error`; ``screw_impedance.screw_pose_error`` gives DQ-CMP eq. 19's.

    Returns:
      (n,) joint torques [Nm, or N for slides], finite for any input.
    """
    valid_state = _all_finite(state)
    valid = valid_state & _all_finite(ref)
    st, rf = _clean(state), _clean(ref)
    # An all-zero (cleaned) reference quaternion normalises to identity, so nothing below is NaN.
    J = st.jac
    n = J.shape[-1]
    K_pos = 0.5 * (rf.K_pos + rf.K_pos.T)
    K_rot = 0.5 * (rf.K_rot + rf.K_rot.T)
    K6 = _blockdiag(K_pos, K_rot)
    M = jnp.where(valid, st.mass, jnp.eye(n, dtype=J.dtype))
    Lam = task_inertia(st.replace(mass=M), params.jac_damping)
    D6 = cartesian_damping(K_pos, K_rot, Lam, params.damping_ratio)
    e = pose_error_fn(st, rf)
    edot = rf.vel - J @ st.qd
    F = K6 @ e + D6 @ edot + rf.wrench_ff
    tau_task = J.T @ F
    JJt = J @ J.T + params.jac_damping ** 2 * jnp.eye(6, dtype=J.dtype)
    Nt = jnp.eye(n, dtype=J.dtype) - J.T @ cholesky.spd_solve(JJt, J)
    tau_null = Nt @ (params.null_stiffness * (params.q_null - st.q) - params.null_damping * st.qd)
    tau = tau_task + tau_null + params.bias_comp * st.bias
    tau = jnp.where(valid, tau, safe_hold(params, state))
    return limit_torque(params, tau, tau_prev)


def safe_hold(params: ImpedanceParams, state: RobotState) -> jnp.ndarray:
    """(n,) safe-hold torque ``bias - hold_damping * qd``; zero if the state is not finite."""
    st = _clean(state)
    return jnp.where(_all_finite(state), st.bias - params.hold_damping * st.qd, 0.0)


def limit_torque(params: ImpedanceParams, tau, tau_prev=None) -> jnp.ndarray:
    """``tau (n,)`` through the rate limit ``|tau - tau_prev| <= dtau_max * control_dt`` (skipped
    when ``tau_prev`` is None; a non-finite ``tau_prev`` counts as 0) and the torque limits."""
    if tau_prev is not None:
        tau_prev = jnp.where(jnp.isfinite(tau_prev), tau_prev, 0.0)
        step = params.dtau_max * params.control_dt
        tau = tau_prev + jnp.clip(tau - tau_prev, -step, step)
    return jnp.clip(tau, -params.tau_max, params.tau_max)
