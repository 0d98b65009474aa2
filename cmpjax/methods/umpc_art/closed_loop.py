"""uMPC-ART's closed loop (Algorithm 2 with Secs. 3.3-3.5) and its baselines, for ``sim.rollout``.

Every control tick, per world (``executor_step``):

1. the sensed wrench enters the streaming spectral features (:mod:`cmpjax.learn.spectral`); on each
   new frame the DDVFA classifies it (-1 = mismatch) and the median filter smooths the label;
2. the stage policy (:mod:`cmpjax.methods.umpc_art.policy`, Algorithm 2) advances on that label and
   gives the pose reference, the stage wrench ``lambda_stage`` and the assembly axis ``n_d``;
3. the uncertainty ``S`` (eqs. 20-21, on the log-likelihood low-passed over ``uncertainty_tau``)
   scores ``z = [e_x, edot_x, lambda_m]`` under the GMM of the nominal reproduction, and sets the Cartesian impedance model (CIM, eq. 18): stiffness (eq. 23),
   damping ``D = 2 zeta sqrt(K)`` and desired wrench ``lambda_d`` (eqs. 24-25);
4. every ``mpc_every`` ticks the AMPC (eq. 16, :mod:`cmpjax.control.ampc`) is solved from the
   measured joint state toward joint references by differential IK of the pose reference held
   over the horizon (displaced across ``n_d`` by the admittance ``Skill.lateral_compliance``);
   its first torque is held until the next solve.

The contact model in free space (our decision, tested in ``tests/test_umpc_art_assembly.py``): the
CIM wrench is *rendered by the controller*, ``tau = u_MPC + J^T (K e_x - D J qd + lambda_d)`` at
the measured state, and it is the same term the MPC's prediction (eq. 17) contains. The
prediction is then exact in free space (the arm model is our own rigid-chain FR3 model, as a
real controller uses its robot model, not the simulator's), ``lambda_d`` (the wDMP wrench or the
exploration force) is really applied, and ``K`` sets the compliance along the assembly axis.
Read literally (the CIM as a prediction of the environment alone), the MPC expects a pull toward
the reference that free space never gives, and barely moves.

Methods are per-world :class:`Knobs` on one executor, so every method of a comparison runs in ONE
batch and one compile (uMPC-ART Sec. 4's list):

* ``CIC``: Cartesian impedance (``control.impedance``, fixed isotropic stiffness, null-space
  posture), no exploration, no alignment check;
* ``MPC``: the AMPC with ``K = D = 0``, no exploration, no alignment check;
* ``MPVIC``: the AMPC with stiffness growing with the pose error, ``lambda_d = lambda_stage``,
  exploration but no alignment check;
* ``uMPC-ART`` (no retrieval), ``r+`` (retrieval), ``r+ stiff`` (``K = K_max``).

Safety: a non-finite state, reference or MPC solve gives the safe-hold torque
(``impedance.safe_hold``), and a world that diverges fails its trial, not the batch.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from cmpjax.control import ampc, impedance
from cmpjax.control.impedance import ImpedanceRef
from cmpjax.geometry import quaternion
from cmpjax.learn import art, gmm as gmm_lib, spectral, uncertainty
from cmpjax.methods.umpc_art import policy as pol
from cmpjax.sim import robots, rollout

# Stiffness laws of :class:`Knobs`.
LAW_UNCERTAINTY, LAW_POSE_ERROR, LAW_ISOTROPIC = 0, 1, 2
CLASSIFIER_LABEL = -2          # Knobs.label: feed the classifier's label (else this constant)


@struct.dataclass
class Classifier:
    """The trained contact classifier: spectral features (static ``spectral``), their fitted
    ``scaler``, the DDVFA hyperparameters ``art`` and learned ``memory``, the median filter width."""

    spectral: spectral.SpectralParams = struct.field(pytree_node=False)
    scaler: spectral.MinMax
    art: art.DDVFAParams
    memory: art.DDVFAState
    median_width: int = struct.field(pytree_node=False, default=5)


@struct.dataclass
class Uncertainty:
    """GMM of the standardised ``(z - loc) / scale`` (``z = [e_x, edot_x, lambda_m]``, 18 dims) and
    the calibration of eq. 21."""

    gmm: gmm_lib.GMM
    calib: uncertainty.Calibration
    loc: jnp.ndarray
    scale: jnp.ndarray


@struct.dataclass
class Knobs:
    """Per-world method settings (arrays; a batch has a leading ``(B,)``).

    Attributes:
      mpc: bool, AMPC + rendered CIM (else CIC, the impedance controller).
      law: stiffness law, ``LAW_UNCERTAINTY`` (eq. 23; ``k_*_min == k_*_max`` fixes it),
        ``LAW_POSE_ERROR`` (MPVIC) or ``LAW_ISOTROPIC`` (CIC: ``k_lin_max``, ``k_ang_max`` on all axes).
      k_lin_min, k_lin_max [N/m], k_ang_min, k_ang_max [Nm/rad]: stiffness bounds.
      retract: bool, add the retraction wrench of eqs. 24-25 to ``lambda_d``.
      explore_s: exploration duration [s] (0: none); check_alignment: bool, the DETECT stage.
      max_retries: retrievals after a failed alignment check (0: uMPC-ART without retrieval).
      label: int, ``CLASSIFIER_LABEL`` or a constant label fed to the stage policy (assistive runs).
    """

    mpc: jnp.ndarray
    law: jnp.ndarray
    k_lin_min: jnp.ndarray
    k_lin_max: jnp.ndarray
    k_ang_min: jnp.ndarray
    k_ang_max: jnp.ndarray
    retract: jnp.ndarray
    explore_s: jnp.ndarray
    check_alignment: jnp.ndarray
    max_retries: jnp.ndarray
    label: jnp.ndarray


def make_knobs(*, mpc: bool, law: int, k_lin: tuple[float, float], k_ang: tuple[float, float], retract: bool,
               explore_s: float, check_alignment: bool, max_retries: int, label: int = CLASSIFIER_LABEL) -> Knobs:
    """One world's :class:`Knobs` (``k_lin``, ``k_ang``: ``(min, max)``)."""
    if law not in (LAW_UNCERTAINTY, LAW_POSE_ERROR, LAW_ISOTROPIC):
        raise ValueError(f"law must be one of 0 (uncertainty), 1 (pose error), 2 (isotropic), got {law!r}")
    for name, (lo, hi) in (("k_lin", k_lin), ("k_ang", k_ang)):
        if not 0.0 <= lo <= hi:
            raise ValueError(f"{name} must be (min, max) with 0 <= min <= max, got {(lo, hi)!r}")
    f = lambda v: jnp.asarray(v, jnp.float32)          # noqa: E731
    i = lambda v: jnp.asarray(v, jnp.int32)            # noqa: E731
    return Knobs(mpc=jnp.asarray(mpc), law=i(law), k_lin_min=f(k_lin[0]), k_lin_max=f(k_lin[1]),
                 k_ang_min=f(k_ang[0]), k_ang_max=f(k_ang[1]), retract=jnp.asarray(retract), explore_s=f(explore_s),
                 check_alignment=jnp.asarray(check_alignment), max_retries=i(max_retries), label=i(label))


@struct.dataclass
class Skill:
    """What every world shares (the ``ParamFn`` parameters of the executor).

    Attributes:
      policy: stage-policy :class:`policy.Params` (its goals move with each world's known goal).
      demo_goal: ``(3,)`` the known goal of the demonstration the wDMPs were fitted on [m].
      mpc: :class:`ampc.Params` (the arm model, weights, limits, solver).
      compliance: :class:`ampc.ComplianceParams` (logistics of eqs. 23-25; the stiffness bounds
        come from each world's :class:`Knobs`).
      classifier, uncertainty: the trained models.
      error_scale: MPVIC: the translation error [m] at which its stiffness is halfway up.
      uncertainty_tau: time constant [s] of the low-pass on the log-likelihood that ``S`` is read
        from (a few ticks' transient, e.g. the wrench estimate's start, is not a contact the
        compliance should react to; unfiltered, one such spike softens the arm, whose larger
        errors then keep ``S`` high).
      reach: the MPC's joint references are the IK of the pose reference moved at most ``reach``
        [m] from the measured TCP (so the joint-space tracking stays postural and does not press a
        blocked TCP toward an unreachable pose; the CIM sets the contact force).
      lateral_compliance: [m/N] admittance across the assembly axis: the MPC tracks the pose
        reference displaced by ``lateral_compliance`` times the stage force plus the sensed contact
        force, both projected off ``n_d`` (0: none). Eq. 23's stiffness is zero across ``n_d``, so
        the arm's lateral compliance is the MPC's own; our task-space weights hold the pose to
        0.1-0.2 mm against the exploration's 6 N, where the paper's soft postural weights let
        the jiggle move the part over the mating surface. With ``1 / lateral_compliance`` N/m
        the exploration sweeps its amplitude over that stiffness, and a contact pushes back until
        the stage force is balanced, not through a position-stiff loop.
      horizon, mpc_every (static): MPC horizon steps, control ticks per MPC solve.
    """

    policy: pol.Params
    demo_goal: jnp.ndarray
    mpc: ampc.Params
    compliance: ampc.ComplianceParams
    classifier: Classifier
    uncertainty: Uncertainty
    error_scale: float = 0.002
    reach: float = 0.003
    uncertainty_tau: float = 0.05
    lateral_compliance: float = 0.0
    horizon: int = struct.field(pytree_node=False, default=5)
    mpc_every: int = struct.field(pytree_node=False, default=2)


@struct.dataclass
class WorldState:
    """One world: its ``knobs``, known goal ``p_goal (3,)``, whether the stage policy has started,
    the stage-policy / MPC / feature-stream / median-filter states, the last MPC torque
    ``tau (n,)``, the filtered label and the uncertainty ``S``."""

    knobs: Knobs
    p_goal: jnp.ndarray
    started: jnp.ndarray
    policy: pol.State
    mpc: ampc.State
    tau: jnp.ndarray
    stream: spectral.StreamState
    median: art.MedianFilterState
    label: jnp.ndarray
    S: jnp.ndarray
    loglik: jnp.ndarray


@struct.dataclass
class Command:
    """Executor -> controller: the impedance reference ``ref`` (pose, diagonal stiffness blocks,
    ``wrench_ff = lambda_d``), the CIM damping ``D (6,)``, the MPC torque ``tau_mpc (n,)`` and
    ``mpc`` (bool: AMPC + rendered CIM, else the impedance law on ``ref``)."""

    ref: ImpedanceRef
    D: jnp.ndarray
    tau_mpc: jnp.ndarray
    mpc: jnp.ndarray


def arm_model(model: mujoco.MjModel, prefix: str = "") -> ampc.ArmModel:
    """The controller's own FR3 model (eq. 17) for a scene: the FR3's DH chain and link inertials,
    the TCP site's offset in the flange frame, and everything mounted on the flange (tool body and
    its subtree, e.g. a grasped part at rest) lumped into one rigid payload."""
    d = mujoco.MjData(model)
    mujoco.mj_forward(model, d)
    tool = model.body(prefix + "fr3_tool").id
    R_t, p_t = d.xmat[tool].reshape(3, 3), d.xpos[tool]
    sub = [b for b in range(model.nbody) if _descends(model, b, tool)]
    m = np.array([model.body_mass[b] for b in sub])
    com_w = np.array([d.xipos[b] for b in sub])
    c_w = (m[:, None] * com_w).sum(0) / m.sum()
    I_w = np.zeros((3, 3))
    for b, mb, cb in zip(sub, m, com_w):
        Rb = d.ximat[b].reshape(3, 3)
        r = cb - c_w
        I_w += Rb @ np.diag(model.body_inertia[b]) @ Rb.T + mb * (r @ r * np.eye(3) - np.outer(r, r))
    I_t = R_t.T @ I_w @ R_t
    com = R_t.T @ (c_w - p_t)                       # in the flange (= tool body) frame
    tcp = R_t.T @ (d.site_xpos[model.site(prefix + "tcp").id] - p_t)
    payload = (float(m.sum()), tuple(com), (I_t[0, 0], I_t[1, 1], I_t[2, 2], I_t[0, 1], I_t[0, 2], I_t[1, 2]))
    return ampc.rigid_chain_model(robots.FR3_DH, robots.FR3_INERTIALS, flange_d=robots.FR3_FLANGE_D,
                                  tcp_offset=tuple(tcp), payload=payload, armature=robots.FR3_ARMATURE)


def _descends(model, b, root) -> bool:
    while b > 0:
        if b == root:
            return True
        b = model.body_parentid[b]
    return False


def init_states(skill: Skill, knobs: Knobs, p_goal, q0) -> WorldState:
    """Batched world states: ``knobs`` with a leading ``(B,)``, known goals ``p_goal (B, 3)``,
    start joints ``q0 (B, n)`` (the MPC's warm start)."""
    p_goal = jnp.asarray(p_goal, jnp.float32)
    B = p_goal.shape[0]
    zero_pol = jax.tree_util.tree_map(jnp.zeros_like, pol.init(skill.policy, jnp.zeros(3), jnp.array([1.0, 0, 0, 0])))
    bcast = lambda t: jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (B,) + jnp.shape(x)), t)   # noqa: E731
    mpc = jax.vmap(lambda q: ampc.init(skill.mpc, q, skill.horizon))(jnp.asarray(q0, jnp.float32))
    return WorldState(knobs=knobs, p_goal=p_goal, started=jnp.zeros((B,), bool), policy=bcast(zero_pol), mpc=mpc,
                      tau=mpc.U[:, 0], stream=bcast(spectral.stream_init(skill.classifier.spectral)),
                      median=bcast(art.median_filter_init(skill.classifier.median_width)),
                      label=jnp.full((B,), -1, jnp.int32), S=jnp.zeros((B,), jnp.float32),
                      loglik=jnp.full((B,), nominal_loglik(skill.uncertainty), jnp.float32))


def policy_params(skill: Skill, ws: WorldState) -> pol.Params:
    """The stage policy of this world: the shared one moved by the world's known goal minus the
    demonstration's (``skill.demo_goal``), with the world's method settings. The exploration's
    goal (eq. 11) is the known goal itself, the hole's centre on the mating surface, so the
    probing direction lies in that surface once the part rests on it (Sec. 4: the jiggle excites
    the EE about the estimated goal in the XY plane)."""
    p, k = skill.policy, ws.knobs
    align = p.align.pose.position
    shift = ws.p_goal - skill.demo_goal
    align_w = p.align.replace(pose=p.align.pose.replace(position=align.replace(goal=align.goal + shift)))
    return p.replace(p_goal=ws.p_goal, align=align_w, explore_duration=k.explore_s,
                     check_alignment=k.check_alignment, max_retries=k.max_retries)


def classify_step(c: Classifier, stream, median, label, wrench):
    """Streaming features -> DDVFA -> median filter for one wrench sample ``(6,)``; the filtered
    label changes on new frames only. Returns ``(stream, median, label)``."""
    stream, (feat, valid) = spectral.stream_step(c.spectral, stream, wrench, c.scaler)
    raw = art.classify_one(c.art, c.memory, feat)
    med_new, filt = art.median_filter_step(median, raw)
    median = jax.tree_util.tree_map(lambda a, b: jnp.where(valid, a, b), med_new, median)
    return stream, median, jnp.where(valid, filt, label)


def uncertainty_features(tcp_pos, tcp_quat, tcp_vel, p_ref, q_ref, wrench) -> jnp.ndarray:
    """``z = [e_x, edot_x, lambda_m]`` ``(..., 18)`` (uMPC-ART Sec. 3.5): the TCP pose error to the
    reference (m, rad), its rate against a resting reference (``-v``, m/s, rad/s) and the sensed
    wrench (N, Nm); every input with the same leading axes."""
    e = jnp.concatenate([p_ref - tcp_pos, quaternion.log_at(tcp_quat, q_ref)], axis=-1)
    return jnp.concatenate([e, -tcp_vel, wrench], axis=-1)


def log_likelihood(u: Uncertainty, z) -> jnp.ndarray:
    """``L(z)`` of eq. 20 for ``z (..., 18)``, floored at 200 nats below the calibration's centre
    (where ``S = 1`` already) and at that floor for a non-finite ``z``."""
    L = gmm_lib.log_prob(u.gmm, (z - u.loc) / u.scale)
    floor = u.calib.center - 200.0
    return jnp.where(jnp.isfinite(L), jnp.maximum(L, floor), floor)


def score(u: Uncertainty, z) -> jnp.ndarray:
    """Uncertainty ``S in [0, 1]`` of eq. 21 for ``z (..., 18)``; 1 (most uncertain) if ``z`` is not finite."""
    return uncertainty.logistic_score(log_likelihood(u, z), u.calib.center, u.calib.slope)


def nominal_loglik(u: Uncertainty) -> jnp.ndarray:
    """A log-likelihood that scores ``S = sigmoid(-7) ~ 1e-3`` (certain): the filter's start."""
    return u.calib.center + 7.0 / jnp.maximum(u.calib.slope, 1e-6)


def stiffness(skill: Skill, k: Knobs, S, n_d, e_pos) -> jnp.ndarray:
    """Diagonal CIM stiffness ``(6,)`` of a world's law: eq. 23 in ``S``; MPVIC's in the translation
    error ``|e_pos|`` (the same logistic, rising from ``k_min`` to ``k_max`` around ``error_scale``);
    or CIC's isotropic ``k_max``."""
    comp = skill.compliance.replace(k_lin_min=k.k_lin_min, k_lin_max=k.k_lin_max,
                                    k_ang_min=k.k_ang_min, k_ang_max=k.k_ang_max)
    K_unc = ampc.adapted_stiffness(comp, S, n_d)
    grow = jax.nn.sigmoid(8.0 * (jnp.linalg.norm(e_pos) / skill.error_scale - 1.0))
    ax = jnp.abs(n_d)
    K_err = jnp.concatenate([(k.k_lin_min + (k.k_lin_max - k.k_lin_min) * grow) * ax,
                             (k.k_ang_min + (k.k_ang_max - k.k_ang_min) * grow) * ax])
    K_iso = jnp.concatenate([jnp.full(3, k.k_lin_max), jnp.full(3, k.k_ang_max)])
    return jnp.select([k.law == LAW_POSE_ERROR, k.law == LAW_ISOTROPIC], [K_err, K_iso], K_unc)


def mpc_target(skill: Skill, p_ref, n_d, force_stage, force_sensed, tcp_pos) -> jnp.ndarray:
    """``(3,)`` the position the MPC's joint references are the IK of: the pose reference
    ``p_ref`` displaced across ``n_d`` by ``skill.lateral_compliance`` times the stage force
    (applied by the arm, N) plus the sensed contact force (on the arm, N), then moved at most
    ``skill.reach`` m from the measured ``tcp_pos`` (:class:`Skill`)."""
    across = jnp.eye(3) - jnp.outer(n_d, n_d)
    gap = p_ref + skill.lateral_compliance * (across @ (force_stage + force_sensed)) - tcp_pos
    return tcp_pos + gap * jnp.minimum(1.0, skill.reach / jnp.maximum(jnp.linalg.norm(gap), 1e-12))


def mpc_params(skill: Skill, k: Knobs, n_d) -> ampc.Params:
    """The MPC of a world: where it renders a CIM (``k_lin_max > 0``), its task-space weights
    are dropped along the assembly axis ``n_d`` (translation and rotation about it, componentwise
    in world axes), so the adapted stiffness of eq. 23 and ``lambda_d`` set the axial motion and
    force, which the MPC's prediction (eq. 17) contains, and the MPC does not hold the axis
    against them (with them, the assistive checks' 10 N push at ``K_max`` moved the TCP about 1 mm
    into a hole it was aligned with, where the CIM alone would give 7 mm). The postural
    joint tracking stays. The MPC baseline (``K = 0``) keeps every weight."""
    if skill.mpc.w_task is None:
        return skill.mpc
    ax = jnp.abs(n_d)
    keep = jnp.where(k.k_lin_max > 0, 1.0 - jnp.concatenate([ax, ax]), 1.0)
    return skill.mpc.replace(w_task=skill.mpc.w_task * keep)


def executor_step(skill: Skill, ws: WorldState, plan, obs, wrench, t_plan, key):
    """One control tick of one world (module docstring); ``sim.rollout.ParamFn(executor_step, skill)``.

    The MPC solves when the tick index within the policy step is a multiple of ``skill.mpc_every``
    (the same for every world, so the batch solves in one ``lax.cond``). Logs ``aux``: ``stage``,
    ``label``, ``S``, ``attempt``, ``K_z``."""
    r, k = obs.robot, ws.knobs
    params = policy_params(skill, ws)
    fresh = pol.init(params, r.tcp_pos, r.tcp_quat)
    pstate = jax.tree_util.tree_map(lambda a, b: jnp.where(ws.started, a, b), ws.policy, fresh)
    stream, median, label = classify_step(skill.classifier, ws.stream, ws.median, ws.label, wrench)
    fed = jnp.where(k.label == CLASSIFIER_LABEL, label, k.label)
    pstate, out = pol.step(params, pstate, pol.Inputs(fed, r.tcp_pos, r.tcp_quat))

    L = log_likelihood(skill.uncertainty, uncertainty_features(r.tcp_pos, r.tcp_quat, r.tcp_vel, out.p_ref, out.q_ref, wrench))
    loglik = ws.loglik + jnp.minimum(1.0, params.dt / skill.uncertainty_tau) * (L - ws.loglik)
    S = uncertainty.logistic_score(loglik, skill.uncertainty.calib.center, skill.uncertainty.calib.slope)
    K = stiffness(skill, k, S, out.n_d, out.p_ref - r.tcp_pos)
    D = 2.0 * skill.compliance.zeta * jnp.sqrt(K)
    lam = out.wrench + jnp.where(k.retract, 1.0, 0.0) * ampc.retraction_wrench(skill.compliance, S, out.n_d, jnp.zeros(3))

    H = skill.horizon
    tick = jnp.round(t_plan / params.dt).astype(jnp.int32)

    def solve(_):
        R_ref = quaternion.to_matrix(out.q_ref)
        p_ik = mpc_target(skill, out.p_ref, out.n_d, lam[:3], wrench[:3], r.tcp_pos)
        ref = ampc.make_reference(skill.mpc, skill.compliance, r.q, jnp.broadcast_to(p_ik, (H, 3)),
                                  jnp.broadcast_to(R_ref, (H, 3, 3)), jnp.broadcast_to(lam, (H, 6)), S, out.n_d)
        ref = ref.replace(K=jnp.broadcast_to(K, (H, 6)), D=jnp.broadcast_to(D, (H, 6)),
                          lam_d=jnp.broadcast_to(lam, (H, 6)))
        st, o = ampc.step(mpc_params(skill, k, out.n_d), ws.mpc, ampc.Inputs(r.q, r.qd, ref))
        return st, o.tau

    mpc_state, tau = jax.lax.cond(tick % skill.mpc_every == 0, solve, lambda _: (ws.mpc, ws.tau), None)
    ref = impedance.impedance_ref(out.p_ref, out.q_ref, jnp.diag(K[:3]), jnp.diag(K[3:]), wrench_ff=lam)
    new = ws.replace(started=jnp.asarray(True), policy=pstate, mpc=mpc_state, tau=tau, stream=stream,
                     median=median, label=label, S=S, loglik=loglik)
    aux = {"stage": out.stage, "label": label, "S": S, "attempt": pstate.attempt, "K_z": K[2]}
    return new, Command(ref=ref, D=D, tau_mpc=tau, mpc=k.mpc), aux


def controller(ip: impedance.ImpedanceParams, state, cmd: Command, tau_prev):
    """The rollout's ``controller_fn``: AMPC worlds apply ``u_MPC + J^T lambda_c`` with the CIM
    wrench ``lambda_c = K e_x - D J qd + lambda_d`` at the measured state (module docstring); CIC
    worlds the impedance law on ``cmd.ref``. Both go through the torque-rate and torque limits, and
    a non-finite input gives the safe hold."""
    cic = impedance.impedance_torque(ip, state, cmd.ref, tau_prev)
    K = jnp.concatenate([jnp.diagonal(cmd.ref.K_pos), jnp.diagonal(cmd.ref.K_rot)])
    lam = K * impedance.pose_error(state, cmd.ref) - cmd.D * (state.jac @ state.qd) + cmd.ref.wrench_ff
    tau = cmd.tau_mpc + state.jac.T @ lam
    ok = jnp.all(jnp.isfinite(tau))
    tau = jnp.where(ok, tau, impedance.safe_hold(ip, state))
    return jnp.where(cmd.mpc, impedance.limit_torque(ip, tau, tau_prev), cic)


def no_policy(ps, obs, key):
    """uMPC-ART replans nothing at the policy rate: the stage policy runs every control tick."""
    return ps, ()


def run(backend, task, physics, skill: Skill, knobs: Knobs, q0, *, key, duration_s: float, log_every: int,
        progress=None, log_qpos: bool = False) -> rollout.RolloutResult:
    """Closed-loop batch: world ``b`` runs the method of ``knobs[b]`` from start joints ``q0 (B, n)``
    toward its known goal ``task.known_goal(physics)[b]``."""
    if abs(skill.policy.dt - task.control_dt) > 1e-12:
        raise ValueError(f"the stage policy steps dt = {skill.policy.dt} s but {task.name} controls every {task.control_dt} s")
    ticks = int(round(task.policy_dt / task.control_dt))
    if ticks % skill.mpc_every:
        raise ValueError(f"mpc_every ({skill.mpc_every}) must divide the {ticks} control ticks of a policy step")
    B = physics.qpos0.shape[0]
    if jnp.shape(knobs.mpc) != (B,):
        raise ValueError(f"knobs must have one entry per world ({B}), got {jnp.shape(knobs.mpc)}")
    ip = impedance.impedance_params(task.robot_info, control_dt=float(task.control_dt))
    ws0 = init_states(skill, knobs, task.known_goal(physics), q0)
    return rollout.rollout(backend, task, physics, no_policy, rollout.ParamFn(executor_step, skill), key=key,
                           impedance_params=ip, controller_fn=controller, policy_state0=jnp.zeros((B,)),
                           executor_state0=ws0, states_batched=True, duration_s=duration_s, log_every=log_every,
                           progress=progress, log_qpos=log_qpos)
