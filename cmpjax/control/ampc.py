"""Uncertainty-adaptive joint-space MPC with a Cartesian impedance contact model (uMPC-ART Sec. 3.4-3.5).

* Prediction model (eq. 17): ``H(q) qdd + C(q, qd) = tau + J_c^T lambda_c`` with the Cartesian
  impedance contact model (CIM, eq. 18) ``lambda_c = K e_x + D edot_x + lambda_d``. Here
  ``e_x = [p_c - p, Log(R_c R^T)]`` is the TCP pose error to the contact reference pose
  ``(p_c, R_c)`` (base frame, position m / rotation vector rad) and ``edot_x = -J qd`` (the
  reference twist is 0); ``K, D`` are diagonal ``(6,)``. Discretised by semi-implicit Euler
  with step ``dt`` and the CIM damping taken implicitly (see :func:`forward_dynamics`).
  The CIM wrench is part of the prediction only: :func:`step` returns the MPC torque ``u_0``, and
  the MPC counts on the environment to supply ``lambda_c``. In free space under a CIM prediction it
  leaves the predicted pull toward ``p_c`` to do the work and barely moves (set ``K = D =
  lambda_d = 0`` there; ``tests/test_ampc.py`` runs both cases).
* MPC problem (eq. 16) in joint space over ``x = (q, qd)``, ``u = tau``:
  ``||x_d(T) - x(T)||_Qf^2 + sum_t ||x_d - x||_Q^2 + ||u - u_ref||_R^2`` with torque box limits
  (clamped iLQR, :mod:`cmpjax.control.ilqr`) and the state box as a quadratic penalty outside
  the box (reconstruction: iLQR has no hard state constraints). ``u_ref`` defaults to the
  gravity torque of the reference (reconstruction: penalising raw torques, as eq. 16 is
  printed, biases tracking by gravity; set ``gravity_offset=False`` for the literal form).
* Uncertainty adaptation (eqs. 23-25): stiffness ``K_i(S) = (K_min + (K_max - K_min) /
  (1 + exp(alpha_K (c_K - S)))) |n_d|`` for i in {linear, angular}, desired wrench
  ``lambda_d(S) = lambda_stage + [F_dr, r_EE x F_dr]``, ``F_dr = (F_min + (F_max - F_min) /
  (1 + exp(alpha_r (c_r - S)))) n_d``. ``|n_d|`` (absolute components) keeps K PSD for any axis
  sign (reconstruction); damping ``D = 2 zeta sqrt(K)`` (unit-mass critical damping scaled by
  ``zeta``; reconstruction, the paper gives no D law).
* Joint references from a Cartesian reference by damped-least-squares differential IK with a
  null-space pull to a rest posture (the paper uses TRAC-IK "closest to the current state").

Arm dynamics come from an :class:`ArmModel` of pure callables; :func:`rigid_chain_model` builds
an exact rigid-body model (Lagrangian, autodiff Coriolis) from modified-DH rows and link
inertials, e.g. ``cmpjax.sim.robots.FR3_DH`` / ``FR3_INERTIALS``.
"""
from __future__ import annotations

from typing import Callable, Sequence

import jax
import jax.numpy as jnp
from flax import struct

from cmpjax._checks import trailing
from cmpjax.control import ilqr
from cmpjax.geometry import cholesky, quaternion
from cmpjax.geometry import dh as dh_kin


# ------------------------------------------------------------------------------------------------
# Arm model
# ------------------------------------------------------------------------------------------------
@struct.dataclass
class ArmModel:
    """Joint-space arm model (static callables).

    Attributes:
      inertia: ``q (n,) -> H (n, n)`` joint-space inertia (kg m^2).
      bias: ``(q, qd) -> C(q, qd) qd + g(q)`` ``(n,)`` (Nm).
      fk: ``q -> (p (3,), R (3, 3))`` TCP pose in the base frame.
      jacobian: ``q -> J (6, n)`` TCP geometric Jacobian, rows ``[v; omega]`` (base frame).
        :func:`autodiff_jacobian` builds one from ``fk``.
      n: number of joints.
    """

    inertia: Callable = struct.field(pytree_node=False)
    bias: Callable = struct.field(pytree_node=False)
    fk: Callable = struct.field(pytree_node=False)
    jacobian: Callable = struct.field(pytree_node=False)
    n: int = struct.field(pytree_node=False)


def autodiff_jacobian(fk: Callable) -> Callable:
    """Geometric Jacobian ``q -> (6, n)`` of a pose map ``fk(q) -> (p, R)`` by autodiff:
    ``J_v = dp/dq``, ``[J_w]_x = dR/dq R^T``."""

    def jac(q):
        Jp = jax.jacfwd(lambda q_: fk(q_)[0])(q)
        R = fk(q)[1]
        dR = jax.jacfwd(lambda q_: fk(q_)[1])(q)  # (3, 3, n)
        W = jnp.einsum("ijn,kj->nik", dR, R)
        return jnp.concatenate([Jp, jnp.stack([W[:, 2, 1], W[:, 0, 2], W[:, 1, 0]], axis=0)], axis=0)

    return jac


def rigid_chain_model(dh: Sequence[Sequence[float]], inertials, flange_d: float = 0.0,
                      tcp_offset=(0.0, 0.0, 0.0), payload=None, armature=None,
                      gravity=(0.0, 0.0, -9.81)) -> ArmModel:
    """Exact rigid-body model of a serial revolute chain, autodiff-free (cheap to linearise).

    ``H = sum_b m_b J_v,b^T J_v,b + J_w,b^T I_b J_w,b + diag(armature)`` with analytic COM
    Jacobians; ``C qd + g`` by recursive Newton-Euler (world frame, gravity as base acceleration).

    Args:
      dh: ``n`` rows ``(a_{i-1}, d_i, alpha_{i-1})`` (m, m, rad), modified DH; joint i rotates about
        the z axis of frame i.
      inertials: ``n`` rows ``(mass kg, com (3,) in frame i, (Ixx, Iyy, Izz, Ixy, Ixz, Iyz) about the com)``.
      flange_d: flange offset along z of the last frame (m).
      tcp_offset: TCP position in the flange frame (m).
      payload: optional ``(mass, com (3,) in flange frame, inertia 6-tuple)`` rigidly on the last link.
      armature: optional ``(n,)`` reflected rotor inertia added to the diagonal of H.
      gravity: ``(3,)`` m/s^2 in the base frame.
    """
    dh = [tuple(float(v) for v in row) for row in dh]
    n = len(dh)
    if any(len(r) != 3 for r in dh) or len(inertials) != n:
        raise ValueError(f"dh must be (n, 3) and inertials have n rows; got {n} rows, {len(inertials)} inertials")
    flange = jnp.array([0.0, 0.0, float(flange_d)])
    bodies = [(float(b[0]), tuple(b[1]), tuple(b[2]), i) for i, b in enumerate(inertials)]
    if payload is not None:
        c = tuple(float(v) for v in payload[1])
        bodies.append((float(payload[0]), (c[0], c[1], c[2] + float(flange_d)), tuple(payload[2]), n - 1))
    masses = jnp.asarray([b[0] for b in bodies])
    coms = jnp.asarray([b[1] for b in bodies])
    link = jnp.asarray([b[3] for b in bodies])

    def _inertia_matrix(v):
        ixx, iyy, izz, ixy, ixz, iyz = (float(a) for a in v)
        return [[ixx, ixy, ixz], [ixy, iyy, iyz], [ixz, iyz, izz]]

    inertias = jnp.asarray([_inertia_matrix(b[2]) for b in bodies])
    arm = jnp.zeros((n,)) if armature is None else jnp.asarray(armature)
    g = jnp.asarray(gravity)
    tcp = flange + jnp.asarray(tcp_offset)

    dh_arr = jnp.asarray(dh)

    def frames(q):
        return dh_kin.link_frames(dh_arr, q)

    def body_kinematics(q):
        Rs, os = frames(q)
        Rb = Rs[link]
        c = os[link] + jnp.einsum("bij,bj->bi", Rb, coms)
        Iw = jnp.einsum("bij,bjk,blk->bil", Rb, inertias, Rb)
        return Rs, os, c, Iw

    def inertia(q):
        Rs, os, c, Iw = body_kinematics(q)
        z = Rs[:, :, 2]  # (n, 3) joint axes
        moves = jnp.arange(n)[None, :] <= link[:, None]  # (B, n)
        Jv = jnp.where(moves[:, None, :], jnp.cross(z[None], c[:, None] - os[None]).swapaxes(1, 2), 0.0)
        Jw = jnp.where(moves[:, None, :], z.T[None], 0.0)
        Hm = jnp.einsum("b,bin,bim->nm", masses, Jv, Jv) + jnp.einsum("bin,bij,bjm->nm", Jw, Iw, Jw)
        Hm = Hm + jnp.diag(arm)
        return 0.5 * (Hm + Hm.T)

    def bias(q, qd):
        Rs, os, c, Iw = body_kinematics(q)
        z = Rs[:, :, 2]
        zero = jnp.zeros(3, q.dtype)

        def fwd(c, inp):  # joint i sits at o_i, fixed in link i-1
            w, wd, a, o_prev = c
            o, zi, qdi = inp
            r = o - o_prev
            a = a + jnp.cross(wd, r) + jnp.cross(w, jnp.cross(w, r))
            wd = wd + jnp.cross(w, zi * qdi)
            w = w + zi * qdi
            return (w, wd, a, o), (w, wd, a)

        _, (ws, wds, aos) = jax.lax.scan(fwd, (zero, zero, -g.astype(q.dtype), zero), (os, z, qd))
        wb, wdb, ab = ws[link], wds[link], aos[link]
        rc = c - os[link]
        acc = ab + jnp.cross(wdb, rc) + jnp.cross(wb, jnp.cross(wb, rc))
        f = masses[:, None] * acc
        mom = (jnp.einsum("bij,bj->bi", Iw, wdb) + jnp.cross(wb, jnp.einsum("bij,bj->bi", Iw, wb))
               + jnp.cross(rc, f))  # about the link origin
        onehot = (link[:, None] == jnp.arange(n)[None]).astype(q.dtype)  # (B, n)
        f_link, m_link = onehot.T @ f, onehot.T @ mom

        def bwd(c, inp):  # F, N: total force and moment (about o_next) of the links beyond i
            F, N, o_next = c
            f_i, m_i, o, zi = inp
            N = N + jnp.cross(o_next - o, F) + m_i
            F = F + f_i
            return (F, N, o), zi @ N

        _, tau = jax.lax.scan(bwd, (zero, zero, os[-1]), (f_link, m_link, os, z), reverse=True)
        return tau

    def fk(q):
        Rs, os = frames(q)
        return os[-1] + Rs[-1] @ tcp, Rs[-1]

    def jacobian(q):
        Rs, os = frames(q)
        p = os[-1] + Rs[-1] @ tcp
        z = Rs[:, :, 2]
        return jnp.concatenate([jnp.cross(z, p - os).T, z.T], axis=0)

    return ArmModel(inertia=inertia, bias=bias, fk=fk, jacobian=jacobian, n=n)


def pose_error(p_ref, R_ref, p, R) -> jnp.ndarray:
    """``[p_ref - p, Log(R_ref R^T)]`` ``(..., 6)`` (m, rad rotation vector in the base frame)."""
    R_err = R_ref @ jnp.swapaxes(R, -1, -2)
    return jnp.concatenate([p_ref - p, quaternion.log(quaternion.from_matrix(R_err))], axis=-1)


# ------------------------------------------------------------------------------------------------
# Uncertainty-adapted contact model (eqs. 23-25)
# ------------------------------------------------------------------------------------------------
@struct.dataclass
class ComplianceParams:
    """Eqs. 23-25 bounds and logistics (slopes < 0 make the arm softer as S rises).

    Stiffness N/m (linear) and Nm/rad (angular); retraction force bounds N (<= 0).
    """

    k_lin_min: float = 100.0
    k_lin_max: float = 1500.0
    k_ang_min: float = 10.0
    k_ang_max: float = 150.0
    alpha_k: float = -20.0
    c_k: float = 0.5
    zeta: float = 1.0
    f_r_min: float = -10.0
    f_r_max: float = 0.0
    alpha_r: float = -20.0
    c_r: float = 0.5


def _logistic(lo, hi, alpha, c, s):
    return lo + (hi - lo) / (1.0 + jnp.exp(alpha * (c - s)))


def adapted_stiffness(params: ComplianceParams, S, n_d) -> jnp.ndarray:
    """Diagonal CIM stiffness ``(..., 6)`` from uncertainty ``S (...)`` and axis ``n_d (..., 3)`` (eq. 23)."""
    n_d = jnp.abs(trailing("n_d", n_d, (3,)))
    S = jnp.asarray(S)[..., None]
    k_l = _logistic(params.k_lin_min, params.k_lin_max, params.alpha_k, params.c_k, S)
    k_a = _logistic(params.k_ang_min, params.k_ang_max, params.alpha_k, params.c_k, S)
    return jnp.concatenate([k_l * n_d, k_a * n_d], axis=-1)


def retraction_wrench(params: ComplianceParams, S, n_d, r_ee) -> jnp.ndarray:
    """``lambda_d,r = [F_dr, r_EE x F_dr]`` ``(..., 6)`` with ``F_dr`` of eq. 25 (eq. 24).

    ``r_ee (..., 3)`` is the EE position relative to the wrench's reference point: the paper's
    base-frame EE position for a wrench about the base origin (a spatial Jacobian), 0 for a
    wrench at the TCP, as the CIM of this module (``ArmModel.jacobian`` is the TCP's)."""
    n_d = trailing("n_d", n_d, (3,))
    F = _logistic(params.f_r_min, params.f_r_max, params.alpha_r, params.c_r, jnp.asarray(S)[..., None]) * n_d
    r_ee, F = jnp.broadcast_arrays(trailing("r_ee", r_ee, (3,)), F)
    return jnp.concatenate([F, jnp.cross(r_ee, F)], axis=-1)


def contact_parameters(params: ComplianceParams, S, n_d, r_ee, wrench_stage):
    """``(K (..., 6), D (..., 6), lambda_d (..., 6))`` of the CIM for uncertainty ``S`` (eqs. 18, 23-25)."""
    K = adapted_stiffness(params, S, n_d)
    lam = trailing("wrench_stage", wrench_stage, (6,)) + retraction_wrench(params, S, n_d, r_ee)
    return K, 2.0 * params.zeta * jnp.sqrt(K), lam


# ------------------------------------------------------------------------------------------------
# Prediction model and MPC
# ------------------------------------------------------------------------------------------------
@struct.dataclass
class StepReference:
    """Per-step MPC data (leading axis H when stacked).

    Attributes:
      q_d, qd_d: ``(n,)`` joint references; u_ref: ``(n,)`` torque reference of the R term.
      p_c, R_c: contact reference pose ``(3,)``, ``(3, 3)``; K, D, lam_d: CIM ``(6,)`` each.
    """

    q_d: jnp.ndarray
    qd_d: jnp.ndarray
    u_ref: jnp.ndarray
    p_c: jnp.ndarray
    R_c: jnp.ndarray
    K: jnp.ndarray
    D: jnp.ndarray
    lam_d: jnp.ndarray


@struct.dataclass
class Params:
    """The arm's prediction model, MPC weights, limits and solver settings.

    Attributes:
      model: the :class:`ArmModel` of eq. 17 (static: pure callables).
      dt: prediction step (s); the paper solves at 200 Hz.
      w_q, w_qd, w_u: ``(n,)`` diagonal Q (position, velocity) and R weights.
      terminal_scale: ``Q_f = terminal_scale * Q``.
      q_min, q_max, qd_max: state box ``(n,)`` (rad, rad/s), penalised by ``w_limit`` outside.
      tau_max: ``(n,)`` torque limits (Nm), enforced by clamping.
      gravity_offset: ``u_ref`` = gravity torque at ``q_d`` if true, else 0.
      solver: :class:`cmpjax.control.ilqr.ILQRParams`.
      w_task: optional ``(6,)`` task-space weights: adds ``||J(q_d) (q - q_d)||^2_diag(w_task)`` to
        the tracking cost (Q and Q_f), the joint error seen as a TCP error (m, rad) to first order,
        so the tracking is stiff in the task's directions rather than per joint (then ``w_q`` is
        the postural part).
    """

    model: ArmModel = struct.field(pytree_node=False)
    dt: float
    w_q: jnp.ndarray
    w_qd: jnp.ndarray
    w_u: jnp.ndarray
    q_min: jnp.ndarray
    q_max: jnp.ndarray
    qd_max: jnp.ndarray
    tau_max: jnp.ndarray
    terminal_scale: float = 10.0
    w_limit: float = 1e3
    gravity_offset: bool = struct.field(pytree_node=False, default=True)
    solver: ilqr.ILQRParams = struct.field(default_factory=lambda: ilqr.ILQRParams(max_iter=5))
    w_task: jnp.ndarray | None = None


def _cim_wrench(p, R, J, qd, ref: StepReference):
    return ref.K * pose_error(ref.p_c, ref.R_c, p, R) - ref.D * (J @ qd) + ref.lam_d


def contact_wrench(model: ArmModel, q, qd, ref: StepReference) -> jnp.ndarray:
    """CIM wrench ``lambda_c (6,)`` (eq. 18) at state ``(q, qd)``."""
    p, R = model.fk(q)
    return _cim_wrench(p, R, model.jacobian(q), qd, ref)


def forward_dynamics(model: ArmModel, q, qd, tau, ref: StepReference, dt=0.0) -> jnp.ndarray:
    """Joint accelerations of eq. 17 with the CIM wrench of eq. 18.

    ``(H + dt J^T D J) qdd = tau + J^T lambda_c - C qd - g``: with ``dt > 0`` the CIM damping is
    integrated implicitly (stable for any D, like MuJoCo's implicitfast); ``dt = 0`` is the
    continuous-time eq. 17.
    """
    p, R = model.fk(q)
    J = model.jacobian(q)
    lam = _cim_wrench(p, R, J, qd, ref)
    A = model.inertia(q) + dt * (J.T * ref.D) @ J
    return cholesky.spd_solve(A, tau + J.T @ lam - model.bias(q, qd))


def mpc_problem(params: Params) -> ilqr.Problem:
    """iLQR problem of eq. 16 with the eq. 17-18 prediction model (state ``(2n,)``, control ``(n,)``)."""
    model = params.model
    n = model.n

    def dynamics(x, u, ref):
        q, qd = x[:n], x[n:]
        qd = qd + params.dt * forward_dynamics(model, q, qd, u, ref, params.dt)
        return jnp.concatenate([q + params.dt * qd, qd])

    def limit_penalty(x):
        q, qd = x[:n], x[n:]
        over = (jnp.maximum(q - params.q_max, 0) ** 2 + jnp.maximum(params.q_min - q, 0) ** 2
                + jnp.maximum(jnp.abs(qd) - params.qd_max, 0) ** 2)
        return params.w_limit * over.sum()

    def tracking(x, ref):
        e = x - jnp.concatenate([ref.q_d, ref.qd_d])
        cost = (jnp.concatenate([params.w_q, params.w_qd]) * e ** 2).sum()
        if params.w_task is not None:
            cost = cost + (params.w_task * (model.jacobian(ref.q_d) @ e[:n]) ** 2).sum()
        return cost

    def stage_cost(x, u, ref):
        return tracking(x, ref) + (params.w_u * (u - ref.u_ref) ** 2).sum() + limit_penalty(x)

    def terminal_cost(x, ref):
        return params.terminal_scale * tracking(x, ref) + limit_penalty(x)

    return ilqr.Problem(dynamics=dynamics, stage_cost=stage_cost, terminal_cost=terminal_cost)


def differential_ik(model: ArmModel, q0, p_ref, R_ref, dt: float, damping: float = 1e-2,
                    q_rest=None, null_gain: float = 0.1, n_sub: int = 2, q_min=None, q_max=None):
    """Joint references along a Cartesian path by damped least squares (no closed-form IK).

    Each reference pose is tracked from the previous joint solution with ``n_sub`` DLS steps
    ``dq = J^T (J J^T + damping^2 I)^-1 e + (I - J^+ J) null_gain (q_rest - q)``, clipped to the
    joint limits, so the solution stays closest to the current state.

    Args:
      q0: ``(n,)`` current joints; p_ref ``(H, 3)``, R_ref ``(H, 3, 3)`` TCP references.
      dt: reference sample time (s) for the joint velocity references.
    Returns:
      ``(q_d (H, n), qd_d (H, n))`` with ``qd_d[t] = (q_d[t] - q_d[t-1]) / dt`` (``q_d[-1] = q0``).
    """
    q0 = trailing("q0", q0, (model.n,))
    p_ref, R_ref = trailing("p_ref", p_ref, (3,)), trailing("R_ref", R_ref, (3, 3))
    q_rest = q0 if q_rest is None else jnp.asarray(q_rest)
    lo = -jnp.inf if q_min is None else jnp.asarray(q_min)
    hi = jnp.inf if q_max is None else jnp.asarray(q_max)
    eye6 = jnp.eye(6, dtype=q0.dtype)

    def dls(q, target):
        p_t, R_t = target
        p, R = model.fk(q)
        J = model.jacobian(q)
        e = pose_error(p_t, R_t, p, R)
        A = J @ J.T + damping ** 2 * eye6
        Jpinv = cholesky.spd_solve(A, J).T          # J^T A^-1, A symmetric
        dq = Jpinv @ e + (jnp.eye(model.n, dtype=q.dtype) - Jpinv @ J) @ (null_gain * (q_rest - q))
        return jnp.clip(q + dq, lo, hi)

    def body(q, target):
        for _ in range(n_sub):
            q = dls(q, target)
        return q, q

    _, qs = jax.lax.scan(body, q0, (p_ref, R_ref))
    prev = jnp.concatenate([q0[None], qs[:-1]], axis=0)
    return qs, (qs - prev) / dt


@struct.dataclass
class State:
    """Warm-start controls ``U (H, n)`` for the next receding-horizon solve."""

    U: jnp.ndarray


def init(params: Params, q, horizon: int) -> State:
    """Warm start with the gravity torque at ``q``."""
    g = params.model.bias(q, jnp.zeros_like(q))
    return State(U=jnp.broadcast_to(g, (horizon, params.model.n)))


def make_reference(params: Params, compliance: ComplianceParams, q, p_ref, R_ref,
                   wrench_stage, S, n_d) -> StepReference:
    """Stacked per-step MPC reference from a Cartesian pose/wrench reference (Algorithm 2, "Global").

    Args:
      q: ``(n,)`` current joints.
      p_ref ``(H, 3)``, R_ref ``(H, 3, 3)``: TCP reference (e.g. wDMP pose) for steps 1..H.
      wrench_stage: ``(H, 6)`` stage wrench (wDMP wrench or exploration force).
      S: scalar uncertainty score in [0, 1]; n_d: ``(3,)`` assembly axis.
    Returns:
      :class:`StepReference` with leading axis H; the CIM reference pose is the pose reference.
    """
    model = params.model
    q_d, qd_d = differential_ik(model, q, p_ref, R_ref, params.dt, q_min=params.q_min, q_max=params.q_max)
    K, D, lam = contact_parameters(compliance, S, n_d, jnp.zeros_like(p_ref), wrench_stage)   # at the TCP
    K, D = jnp.broadcast_to(K, lam.shape), jnp.broadcast_to(D, lam.shape)
    if params.gravity_offset:
        u_ref = jax.vmap(lambda qq: model.bias(qq, jnp.zeros_like(qq)))(q_d)
    else:
        u_ref = jnp.zeros_like(q_d)
    return StepReference(q_d=q_d, qd_d=qd_d, u_ref=u_ref, p_c=p_ref, R_c=R_ref, K=K, D=D, lam_d=lam)


@struct.dataclass
class Inputs:
    """One MPC tick's inputs: measured joint state ``q, qd (n,)`` and the stacked
    :class:`StepReference` ``ref`` (leading axis H; the last entry also serves as terminal reference)."""

    q: jnp.ndarray
    qd: jnp.ndarray
    ref: StepReference


@struct.dataclass
class Outputs:
    """``tau (n,)``: the first optimal torque, clamped to ``tau_max``; ``solution``: the iLQR
    :class:`~cmpjax.control.ilqr.Solution` of this tick."""

    tau: jnp.ndarray
    solution: ilqr.Solution


def step(params: Params, state: State, inputs: Inputs) -> tuple[State, Outputs]:
    """One receding-horizon AMPC solve (eq. 16). Scan-able at the MPC rate.

    The state holds the shifted plan. A non-finite solve falls back to the reference torque
    ``u_ref[0]`` (safe hold) and resets the warm start.
    """
    n, ref = params.model.n, inputs.ref
    x0 = jnp.concatenate([trailing("q", inputs.q, (n,)), trailing("qd", inputs.qd, (n,))])
    term = jax.tree.map(lambda a: a[-1], ref)
    sol = ilqr.solve(mpc_problem(params), params.solver, x0, state.U, ref, term,
                     -params.tau_max, params.tau_max)
    ok = jnp.all(jnp.isfinite(sol.U))
    tau = jnp.where(ok, sol.U[0], jnp.clip(ref.u_ref[0], -params.tau_max, params.tau_max))
    U_next = jnp.where(ok, ilqr.shift_controls(sol.U), ref.u_ref)
    return State(U=U_next), Outputs(tau=tau, solution=sol)
