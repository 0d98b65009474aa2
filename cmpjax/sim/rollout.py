"""Batched closed-loop rollout: policy rate > control rate > physics substeps.

    every policy_dt:   policy_state, plan = policy_fn(policy_state, obs, key)            (replan)
    every control_dt:  sensing_state, wrench = sensing.estimate_wrench(...)
                       exec_state, ref = executor_fn(exec_state, plan, obs, wrench, t_plan, key)
                       tau = controller_fn(impedance_params, obs.robot, ref, tau_prev)   (default: impedance_torque)
                       event_state, events = task.events_step(event_state, obs, wrench)
                       backend.step_control(worlds, tau, task.joint_torque(physics, obs, event_state))

With ``camera`` (:mod:`cmpjax.sim.camera`) the policy and the executor get the camera's view of
``obs`` (noisy, delayed object poses; the logged ``policy_obs`` too), events and physics the truth.

All user functions are pure and written for ONE world; the rollout vmaps them. In a scene of
``A > 1`` arms (``task.robot_infos``) the sensing filter and the controller run per arm (vmapped
over the leading arm axis of ``obs.robot``), the executor returns an ``ImpedanceRef`` with a
leading ``(A,)`` and the per-arm torques ``(A, n)`` go to the arms' actuators in order. A policy or executor
given as a :class:`ParamFn` passes its parameters (network weights) as traced arguments, so
rollouts that differ only in those weights (checkpoints of one training) share one compile. On a JAX backend
(``mjx``) the whole rollout is one jitted function of nested ``lax.scan``s; on the ``mujoco``
backend a Python loop calls ONE jitted tick function on the batch per control tick (the same
function, so both backends run the same control code and random numbers).

Logging: one entry per ``log_every`` control ticks (the first tick of each group), leading axes
``(B, T)``. Failed worlds (``failed``/``reason``, see ``sim.types``) are frozen by the backend and
logged; they never stop the batch.
"""
from __future__ import annotations

from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cmpjax.control import impedance
from cmpjax.control.impedance import ImpedanceParams, ImpedanceRef
from cmpjax.sim import camera as cam
from cmpjax.sim import sensing
from cmpjax.sim.backends.protocol import Backend
from cmpjax.sim.sensing import SensingParams
from cmpjax.sim.types import Events, PhysicsParams, SimObs

Pytree = Any


@struct.dataclass
class RolloutLog:
    """Decimated per-tick log, every field with leading ``(B, T)``.

    Attributes: time (s); tcp_pos (3); tcp_quat (4); tcp_vel (6); ref: ImpedanceRef; wrench (6)
    sensed base-frame wrench; tau (n) commanded torque (in a scene of ``A > 1`` arms these robot
    fields carry an arm axis after ``(B, T)``: tcp_pos (B, T, A, 3), ...); contact_force (npair); body_pos (nbt, 3);
    joint_pos (njt); policy_obs (obs_dim) ``task.observe(obs)``, the policy's view of the tick (so
    datasets can be cut from logs); events: Events; aux: the executor's diagnostics dict ({} if
    none); failed (bool); reason (int32); qpos (nq) the whole scene's generalized positions, only
    with ``rollout(..., log_qpos=True)`` (else None), to render the trial.
    """

    time: jnp.ndarray
    tcp_pos: jnp.ndarray
    tcp_quat: jnp.ndarray
    tcp_vel: jnp.ndarray
    ref: ImpedanceRef
    wrench: jnp.ndarray
    tau: jnp.ndarray
    contact_force: jnp.ndarray
    body_pos: jnp.ndarray
    joint_pos: jnp.ndarray
    policy_obs: jnp.ndarray
    events: Events
    aux: dict
    failed: jnp.ndarray
    reason: jnp.ndarray
    qpos: Any = None


@struct.dataclass
class RolloutResult:
    """Rollout output. ``log``: RolloutLog (B, T, ...); ``final_obs``: SimObs (B, ...);
    ``success``: (B,) task success and not failed; ``failed``/``reason``: (B,) final world status;
    ``policy_state``/``executor_state``/``event_state``: final states (B, ...)."""

    log: RolloutLog
    final_obs: SimObs
    success: jnp.ndarray
    failed: jnp.ndarray
    reason: jnp.ndarray
    policy_state: Pytree
    executor_state: Pytree
    event_state: Pytree


@struct.dataclass
class _Carry:
    policy_state: Pytree
    executor_state: Pytree
    sensing_state: sensing.SensingState
    event_state: Pytree
    tau_prev: jnp.ndarray
    camera_state: Pytree = None   # cam.CameraState per world, None without a camera


class ParamFn(struct.PyTreeNode):
    """``fn(params, *args)`` as a callable pytree, for ``policy_fn``/``executor_fn`` of :func:`rollout`.

    ``params`` (any pytree of arrays, e.g. a trained model) enters the rollout's jitted functions as
    an argument instead of a compile-time constant; ``fn`` (static) keys the compile cache, so it
    must be one stable object (module-level or cached, not a fresh closure per call) for rollouts
    with other ``params`` of the same structure to reuse the compile."""

    fn: Callable = struct.field(pytree_node=False)
    params: Pytree

    def __call__(self, *args):
        return self.fn(self.params, *args)


def _unbind(f):
    """``(static function, params, bound)`` of a policy/executor: a ParamFn's parts, else ``(f, None, False)``."""
    return (f.fn, f.params, True) if isinstance(f, ParamFn) else (f, None, False)


def _strong(x):
    """Array with a fixed (non-weak) dtype, so a scan/jit carry keeps one type across ticks."""
    x = jnp.asarray(x)
    return jnp.array(x, dtype=x.dtype)


def _broadcast(tree, B):
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(_strong(x), (B,) + jnp.shape(x)), tree)


def _world_keys(key, i, B, lo=0, n=None):
    """Keys of worlds ``lo .. lo+n-1`` (default all ``B``) for stream ``i``: rows of the whole
    batch's split, so a part of the batch draws what those worlds draw in the whole."""
    keys = jax.random.split(jax.random.fold_in(key, i), B)
    return keys if n is None or n == B else jax.lax.dynamic_slice_in_dim(keys, lo, n)


def log_every_for(task, rate_hz: float) -> int:
    """``log_every`` for about ``rate_hz`` logged ticks per second: the largest divisor of a policy
    step's control ticks that is at most ``1 / (rate_hz control_dt)`` (at least 1)."""
    ticks = int(round(task.policy_dt / task.control_dt))
    want = max(1, int(round(1.0 / (rate_hz * task.control_dt))))
    return max(d for d in range(1, ticks + 1) if ticks % d == 0 and d <= want)


def policy_steps(task, duration_s: float | None = None) -> int:
    """Policy steps of an episode of ``duration_s`` s (default ``task.max_time_s``), at least one."""
    duration_s = task.max_time_s if duration_s is None else duration_s
    return max(1, int(round(duration_s / task.policy_dt)))


def rollout(backend: Backend, task, physics: PhysicsParams, policy_fn: Callable, executor_fn: Callable, *,
            key: jax.Array, impedance_params: ImpedanceParams, sensing_params: SensingParams | None = None,
            controller_fn: Callable | None = None, policy_state0: Pytree = (), executor_state0: Pytree = (),
            states_batched: bool = False, duration_s: float | None = None, log_every: int = 1,
            scan: bool | None = None, progress: Callable[[int, int], None] | None = None,
            log_qpos: bool = False, event_state0: Pytree = None,
            camera: cam.CameraParams | None = None, privileged_executor: bool = False,
            pipeline: bool = False) -> RolloutResult:
    """Run a closed-loop batch of ``B = physics.qpos0.shape[0]`` worlds.

    Args:
      backend: a :class:`~cmpjax.sim.backends.protocol.Backend` from ``sim.backends.make_backend`` (built for ``task``).
      task: a ``sim.tasks.base.Task`` (rates, events, success, joint_torque).
      physics: PhysicsParams with leading (B,) axis.
      policy_fn: ``(policy_state, obs: SimObs, key) -> (policy_state, plan)``, called every policy_dt
        (a plain function or a :class:`ParamFn`; so may ``executor_fn`` be).
      executor_fn: ``(exec_state, plan, obs: SimObs, wrench (6,) or (A, 6), t_plan (), key) -> (exec_state,
        ImpedanceRef)`` or ``-> (exec_state, ImpedanceRef, aux)`` with ``aux`` a dict of arrays
        logged as ``RolloutLog.aux`` (executor diagnostics), every control tick; ``t_plan`` is the
        time since the last replan [s].
      key: PRNG key (sensor noise, policy and executor randomness).
      impedance_params: for the controller (rate-limited by the previous command); with ``A > 1``
        arms one per arm stacked on a leading axis (``impedance.impedance_params_per_arm``).
        sensing_params: default ``sensing.sensing_params(dt=control_dt)``.
      controller_fn: ``(impedance_params, robot_state, ref, tau_prev) -> tau`` for one arm (vmapped
        over the arms of a multi-arm scene); default ``impedance.impedance_torque``.
      policy_state0, executor_state0: initial states for ONE world (broadcast), or (B, ...) if
        ``states_batched``.
      duration_s: episode length (default ``task.max_time_s``), rounded to whole policy steps.
      log_every: log one tick in ``log_every``; must divide ``policy_dt / control_dt``.
      scan: run as one jitted nested ``lax.scan`` (default: ``backend.is_jax``); False runs the
        Python loop over jitted ticks, which also works with ``mjx`` (short compiles, for tests).
      progress: ``(policy steps done, total)``, called after every policy step of the Python loop
        (a scanned rollout is one call: no progress inside it).
      log_qpos: also log the scene's generalized positions (``RolloutLog.qpos``, for clips).
      event_state0: per-world initial event states ``(B, ...)`` instead of ``task.events_init()``
        for all (e.g. a simulated operator's parameters, which ``events_step`` and ``joint_torque``
        then read).
      camera: a camera model (``camera.camera_params``) between the objects and every policy and
        executor; None: they see the exact object state.
      privileged_executor: with a camera, the executor still sees the true state (a scripted
        demonstrator, as the human teacher sees the scene) while the policy and the logged
        ``policy_obs`` get the camera's view.
      pipeline: the Python loop in two halves of the batch, one half's physics beside the other's
        control (:func:`_rollout_pipelined`; needs a backend with ``start_step``, e.g. ``mujoco``,
        and an even ``B``). Off by default; ``benchmarks/bench_sim.py --pipeline off,on`` measures
        whether it pays on a machine (``benchmarks/README.md``).

    Returns:
      RolloutResult.
    """
    ticks = int(round(task.policy_dt / task.control_dt))
    if ticks < 1 or abs(ticks * task.control_dt - task.policy_dt) > 1e-9:
        raise ValueError(f"policy_dt {task.policy_dt} must be a multiple of control_dt {task.control_dt}")
    if log_every < 1 or ticks % log_every:
        raise ValueError(f"log_every must divide policy_dt / control_dt = {ticks}, got {log_every}")
    n_policy = policy_steps(task, duration_s)
    B = physics.qpos0.shape[0]
    A = len(task.robot_infos)
    if A > 1 and (jnp.ndim(impedance_params.q_null) != 2 or jnp.shape(impedance_params.q_null)[0] != A):
        raise ValueError(f"task {task.name!r} has {A} arms: impedance_params needs one set per arm on a leading "
                         f"axis (impedance.impedance_params_per_arm), got q_null of shape "
                         f"{jnp.shape(impedance_params.q_null)}")
    if sensing_params is None:
        sensing_params = sensing.sensing_params(dt=task.control_dt)
    policy_fn, policy_params, policy_bound = _unbind(policy_fn)
    executor_fn, executor_params, executor_bound = _unbind(executor_fn)
    hp = dict(impedance=impedance_params, sensing=sensing_params, camera=camera,
              privileged_executor=bool(privileged_executor), key=key, policy_state0=policy_state0,
              executor_state0=executor_state0, event_state0=event_state0, policy_params=policy_params, executor_params=executor_params)
    scan = backend.is_jax if scan is None else scan
    if scan and not backend.is_jax:
        raise ValueError(f"scan=True needs a JAX backend, got {backend.name!r}")
    can_pipeline = not scan and hasattr(backend, "start_step") and B % 2 == 0
    if pipeline and not can_pipeline:
        raise ValueError(f"pipeline=True needs the Python loop (scan=False) on a backend with start_step (mujoco) "
                         f"and an even batch; got backend {backend.name!r}, scan={scan}, B={B}")
    fns = _functions(task, policy_fn, policy_bound, executor_fn, executor_bound, controller_fn, B, ticks,
                     bool(states_batched), B // 2 if pipeline else B)
    worlds = backend.reset(physics)
    physics = jax.tree_util.tree_map(jnp.asarray, physics)
    if scan:
        return _rollout_jax(backend, worlds, physics, hp, fns, n_policy, ticks, log_every, task.control_dt, log_qpos)
    loop = _rollout_pipelined if pipeline else _rollout_python
    return loop(backend, worlds, physics, hp, fns, n_policy, ticks, log_every, task.control_dt, progress, log_qpos)


_CACHE: dict = {}
_TICK_CACHE: dict = {}
_CAMERA_STREAM = 0x63616D   # fold_in tag of the camera's random numbers (the other streams stay as without one)


def camera_view(camera_state, obs: SimObs) -> SimObs:
    """What the policy and the executor of one world see: the camera's view (``camera_state``, a
    ``cam.CameraState``), or ``obs`` without a camera (``None``)."""
    return obs if camera_state is None else cam.view(camera_state, obs)


def _cached(cache: dict, key_, task, build):
    """``cache[key_]`` (built by ``build()`` on a miss); entries hold ``task`` (keyed by its id)."""
    hit = cache.get(key_)
    if hit is not None and hit["task"] is task:
        return hit
    out = dict(build(), task=task)
    if len(cache) >= 32:
        cache.pop(next(iter(cache)))
    cache[key_] = out
    return out


def _functions(task, policy_fn, policy_bound, executor_fn, executor_bound, controller_fn, B, ticks, states_batched,
               n=None):
    """Per-world/batch closures for these static inputs, cached (with their jitted forms) so repeated
    rollouts with the same functions do not recompile. Hyperparameters and the parameters of bound
    (:class:`ParamFn`) functions travel in ``hp``. The control tick does not read the policy: it is
    cached without it (:func:`_tick_functions`), so rollouts with other policies but the same
    executor (GIPD's replay and curriculum rollouts) share its one compile. ``n`` (default ``B``):
    the tick and the policy run on ``n`` worlds of the batch at a time, from the world given as
    their last argument ``lo`` (the pipelined loop's halves)."""
    n = B if n is None else n
    key_ = (id(task), policy_fn, policy_bound, executor_fn, executor_bound, controller_fn, B, ticks, states_batched, n)
    return _cached(_CACHE, key_, task, lambda: _build_functions(
        task, policy_fn, policy_bound, executor_fn, executor_bound, controller_fn, B, ticks, states_batched, n))


def _tick_functions(task, executor_fn, executor_bound, controller_fn, B, n):
    """``batch_tick`` (one control tick of ``n`` worlds of the batch of ``B``: sensing, executor,
    controller, events) and its jitted form, cached by its static inputs."""
    key_ = (id(task), executor_fn, executor_bound, controller_fn, B, n)
    return _cached(_TICK_CACHE, key_, task, lambda: _build_tick(task, executor_fn, executor_bound, controller_fn, B, n))


def _build_tick(task, executor_fn, executor_bound, controller_fn, B, n):
    njt = len(task.sensors.tracked_joints)
    A = len(task.robot_infos)

    def executor(hp, *args):
        return executor_fn(hp["executor_params"], *args) if executor_bound else executor_fn(*args)

    arm_ctrl = impedance.impedance_torque if controller_fn is None else controller_fn

    def sense(params, robot, key, state):
        if A == 1:
            return sensing.estimate_wrench(params, robot, key, state)
        return jax.vmap(sensing.estimate_wrench, in_axes=(None, 0, 0, 0))(params, robot, jax.random.split(key, A), state)

    ctrl = arm_ctrl if A == 1 else jax.vmap(arm_ctrl)

    def world_tick(carry: _Carry, obs, plan, t_plan, key, phys, hp):
        k_s, k_e = jax.random.split(key)
        s_state, wrench = sense(hp["sensing"], obs.robot, k_s, carry.sensing_state)
        seen = camera_view(carry.camera_state, obs)
        shown = seen if carry.camera_state is None else jax.tree_util.tree_map(
            lambda t, c: jnp.where(hp["privileged_executor"], t, c), obs, seen)
        e_state, ref, *aux = executor(hp, carry.executor_state, plan, shown, wrench, t_plan, k_e)
        tau = ctrl(hp["impedance"], obs.robot, ref, carry.tau_prev)
        ev_state, events = task.events_step(carry.event_state, obs, wrench)
        jt = task.joint_torque(phys, obs, ev_state)
        jt = jnp.zeros((njt,), tau.dtype) if jt is None else jt
        log = dict(time=obs.time, tcp_pos=obs.robot.tcp_pos, tcp_quat=obs.robot.tcp_quat, tcp_vel=obs.robot.tcp_vel,
                   ref=ref, wrench=wrench, tau=tau, contact_force=obs.contact_force, body_pos=obs.body_pos,
                   joint_pos=obs.joint_pos, policy_obs=task.observe(seen), events=events,
                   aux=aux[0] if aux else {})
        c_state = (None if hp["camera"] is None
                   else cam.step(hp["camera"], carry.camera_state, obs, jax.random.fold_in(key, _CAMERA_STREAM)))
        return (carry.replace(executor_state=e_state, sensing_state=s_state, event_state=ev_state, tau_prev=tau,
                              camera_state=c_state),
                tau.reshape(-1), jt, log)

    def batch_tick(carry, obs, plan, t_plan, i, phys, hp, lo=0):
        return jax.vmap(world_tick, in_axes=(0, 0, 0, None, 0, 0, None))(
            carry, obs, plan, t_plan, _world_keys(hp["key"], 2 * i + 1, B, lo, n), phys, hp)

    return dict(batch_tick=batch_tick, tick_jit=jax.jit(batch_tick))


def _build_functions(task, policy_fn, policy_bound, executor_fn, executor_bound, controller_fn, B, ticks, states_batched,
                     n):
    A = len(task.robot_infos)
    tick = _tick_functions(task, executor_fn, executor_bound, controller_fn, B, n)

    def policy(hp, *args):
        return policy_fn(hp["policy_params"], *args) if policy_bound else policy_fn(*args)

    def batch_policy(carry, obs, p, hp, lo=0):
        ps, plan = jax.vmap(lambda *a: policy(hp, *a))(carry.policy_state, jax.vmap(camera_view)(carry.camera_state, obs),
                                                        _world_keys(hp["key"], 2 * p * ticks, B, lo, n))
        return carry.replace(policy_state=ps), plan

    def init_carry(obs, hp):
        ps = jax.tree_util.tree_map(_strong, hp["policy_state0"]) if states_batched else _broadcast(hp["policy_state0"], B)
        es = (jax.tree_util.tree_map(_strong, hp["executor_state0"]) if states_batched
              else _broadcast(hp["executor_state0"], B))
        s0 = sensing.init(hp["sensing"])
        s0 = s0 if A == 1 else _broadcast(s0, A)
        return _Carry(policy_state=ps, executor_state=es, sensing_state=_broadcast(s0, B),
                      event_state=(_broadcast(task.events_init(), B) if hp["event_state0"] is None
                                   else jax.tree_util.tree_map(_strong, hp["event_state0"])),
                      tau_prev=obs.robot.bias,
                      camera_state=(None if hp["camera"] is None else jax.vmap(cam.init, in_axes=(None, 0, 0))(
                          hp["camera"], obs, _world_keys(jax.random.fold_in(hp["key"], _CAMERA_STREAM), 0, B))))

    def finish(log, obs, carry, status):
        success = jax.vmap(task.success)(obs, carry.event_state) & ~status.failed
        return RolloutResult(log=log, final_obs=obs, success=success, failed=status.failed, reason=status.reason,
                             policy_state=carry.policy_state, executor_state=carry.executor_state,
                             event_state=carry.event_state)

    return dict(batch_tick=tick["batch_tick"], batch_policy=batch_policy, init_carry=init_carry, finish=finish,
                tick_jit=tick["tick_jit"], policy_jit=jax.jit(batch_policy), runs={})


def _stack_logs(logs, failed, reason):
    """List over T of dict (B, ...) -> RolloutLog (B, T, ...); or a list over parts of the batch
    of such lists (with ``failed``/``reason`` one (B_k, T) array per part), joined along B.

    Stacked on the host with NumPy: ``jnp.stack`` of thousands of per-tick arrays compiles one
    giant XLA concatenation (minutes on CPU for a 1500-tick episode)."""
    if logs and isinstance(logs[0], list):
        parts = [jax.tree_util.tree_map(lambda *xs: np.stack([np.asarray(x) for x in xs], axis=1), *p) for p in logs]
        stacked = jax.tree_util.tree_map(lambda *xs: jnp.asarray(np.concatenate(xs)), *parts)
        failed, reason = np.concatenate(failed), np.concatenate(reason)
    else:
        stacked = jax.tree_util.tree_map(lambda *xs: jnp.asarray(np.stack([np.asarray(x) for x in xs], axis=1)), *logs)
    return RolloutLog(failed=failed, reason=reason, **stacked)


def _split_hp(hp):
    """``(hp_tick, hp_policy)``: each jitted call gets only what it reads, so a policy network's
    weights are not flattened and checked at every control tick, nor the executor's at every replan."""
    hp_tick = dict(hp, policy_params=None, policy_state0=None, executor_state0=None, event_state0=None)
    return hp_tick, dict(hp_tick, policy_params=hp["policy_params"], executor_params=None)


def _rollout_python(backend, worlds, physics, hp, fns, n_policy, ticks, log_every, control_dt, progress=None,
                    log_qpos=False):
    tick_fn, policy = fns["tick_jit"], fns["policy_jit"]
    obs = backend.observe(worlds)
    carry = fns["init_carry"](obs, hp)
    hp_tick, hp_policy = _split_hp(hp)
    logs, failed, reason = [], [], []
    for p in range(n_policy):
        carry, plan = policy(carry, obs, jnp.asarray(p), hp_policy)
        for c in range(ticks):
            i = p * ticks + c
            carry, tau, jt, log = tick_fn(carry, obs, plan, jnp.asarray(c * control_dt, jnp.float32), jnp.asarray(i),
                                          physics, hp_tick)
            if c % log_every == 0:
                logs.append(dict(log, qpos=backend.qpos(worlds)) if log_qpos else log)
                st = backend.status(worlds)
                failed.append(st.failed)
                reason.append(st.reason)
            worlds = backend.step_control(worlds, tau, jt if jt.shape[-1] else None)
            obs = backend.observe(worlds)
        if progress is not None:
            progress(p + 1, n_policy)
    return fns["finish"](_stack_logs(logs, np.stack(failed, 1), np.stack(reason, 1)), obs, carry,
                         backend.status(worlds))


def _rollout_pipelined(backend, worlds, physics, hp, fns, n_policy, ticks, log_every, control_dt, progress=None,
                       log_qpos=False):
    """:func:`_rollout_python` with the batch in two halves whose physics and control overlap.

    Schedule, tick ``i``: the backend steps half 0's tick ``i`` (``backend.start_step``: its worker
    processes or a helper thread) while this process computes half 1's controls of tick ``i``;
    then it steps half 1 while this process observes half 0 and computes its controls of tick
    ``i + 1``. The parent's serial share (observation transfer, policy, executor, controller,
    logging) hides behind the other half's physics instead of adding to it. Each world computes
    what it does in :func:`_rollout_python` (its own rows of the batch's random keys; every
    function vmapped per world), so the results agree to the rounding of the batch size's programs."""
    tick_fn, policy = fns["tick_jit"], fns["policy_jit"]
    B = worlds.n_worlds
    parts = (slice(0, B // 2), slice(B // 2, B))
    take = lambda tree, s: jax.tree_util.tree_map(lambda x: x[s], tree)
    carry0 = fns["init_carry"](backend.observe(worlds), hp)
    carry = [take(carry0, s) for s in parts]
    obs = [backend.observe(worlds, s) for s in parts]
    phys = [take(physics, s) for s in parts]
    los = [jnp.asarray(s.start) for s in parts]
    hp_tick, hp_policy = _split_hp(hp)
    plan = [None, None]
    logs, failed, reason = [[], []], [[], []], [[], []]

    def controls(k, i):   # half k's commands of tick i, from its observation after tick i - 1
        p, c = divmod(i, ticks)
        if c == 0:
            carry[k], plan[k] = policy(carry[k], obs[k], jnp.asarray(p), hp_policy, los[k])
        carry[k], tau, jt, log = tick_fn(carry[k], obs[k], plan[k], jnp.asarray(c * control_dt, jnp.float32),
                                         jnp.asarray(i), phys[k], hp_tick, los[k])
        if c % log_every == 0:
            logs[k].append(dict(log, qpos=backend.qpos(worlds, parts[k])) if log_qpos else log)
            st = backend.status(worlds, parts[k])
            failed[k].append(st.failed)
            reason[k].append(st.reason)
        return tau, (jt if jt.shape[-1] else None)

    T = n_policy * ticks
    pending = backend.start_step(worlds, *controls(0, 0), rows=parts[0])
    for i in range(T):
        cmd = controls(1, i)
        pending.wait()
        obs[0] = backend.observe(worlds, parts[0])
        pending = backend.start_step(worlds, *cmd, rows=parts[1])
        if i + 1 < T:
            cmd = controls(0, i + 1)
        pending.wait()
        obs[1] = backend.observe(worlds, parts[1])
        if i + 1 < T:
            pending = backend.start_step(worlds, *cmd, rows=parts[0])
        if progress is not None and (i + 1) % ticks == 0:
            progress((i + 1) // ticks, n_policy)
    log = _stack_logs(logs, [np.stack(f, 1) for f in failed], [np.stack(r, 1) for r in reason])
    carry = jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *carry)
    return fns["finish"](log, backend.observe(worlds), carry, backend.status(worlds))


def _rollout_jax(backend, worlds, physics, hp, fns, n_policy, ticks, log_every, control_dt, log_qpos=False):
    run_key = (id(backend), n_policy, log_every, log_qpos)
    hit = fns["runs"].get(run_key)
    if hit is not None and hit[0] is backend:
        return hit[1](worlds, physics, hp)
    groups = ticks // log_every
    batch_tick, batch_policy = fns["batch_tick"], fns["batch_policy"]

    def one_tick(state, c, p, plan, log_it, physics, hp):
        worlds, carry, obs = state
        i = p * ticks + c
        carry, tau, jt, log = batch_tick(carry, obs, plan, (c * control_dt).astype(jnp.float32), i, physics, hp)
        st = backend.status(worlds)
        qpos = backend.qpos(worlds) if log_it and log_qpos else None
        worlds = backend.step_control(worlds, tau, jt if jt.shape[-1] else None)
        obs = backend.observe(worlds)
        entry = dict(log, failed=st.failed, reason=st.reason) if log_it else None
        if qpos is not None:
            entry["qpos"] = qpos
        return (worlds, carry, obs), entry

    def group(state, g, p, plan, physics, hp):
        state, entry = one_tick(state, g * log_every, p, plan, True, physics, hp)
        if log_every > 1:
            state, _ = jax.lax.scan(lambda s, c: (one_tick(s, c, p, plan, False, physics, hp)[0], None), state,
                                    g * log_every + jnp.arange(1, log_every))
        return state, entry

    def policy_step(state, p, physics, hp):
        worlds, carry, obs = state
        carry, plan = batch_policy(carry, obs, p, hp)
        return jax.lax.scan(lambda s, g: group(s, g, p, plan, physics, hp), (worlds, carry, obs), jnp.arange(groups))

    def run(worlds, physics, hp):
        obs = backend.observe(worlds)
        state = (worlds, fns["init_carry"](obs, hp), obs)
        (worlds, carry, obs), entries = jax.lax.scan(lambda s, p: policy_step(s, p, physics, hp), state,
                                                     jnp.arange(n_policy))
        # entries: (n_policy, groups, B, ...) -> (B, T, ...)
        entries = jax.tree_util.tree_map(
            lambda x: jnp.moveaxis(x.reshape((n_policy * groups,) + x.shape[2:]), 0, 1), entries)
        return fns["finish"](RolloutLog(**entries), obs, carry, backend.status(worlds))

    # The backend's XLA options (e.g. mjx's) cover the whole rollout: its step is inlined here.
    run = jax.jit(run, compiler_options=backend.compiler_options)
    fns["runs"][run_key] = (backend, run)
    return run(worlds, physics, hp)
