"""The simulated operator (cmpjax.sim.operator): its point Jacobian against MuJoCo's on every FR3
link, its force profile (rise, plateau with tremor, let go once the TCP moved as far as meant),
its ground-truth intention, and in closed loop: the push reaches the robot's external torque
exactly and the momentum observer's estimate (Energy tanks eq. 8) within 3% on every link it can
touch, and it moves the TCP where the person means."""
import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from cmpjax.control import impedance, observer
from cmpjax.geometry import dh
from cmpjax.sim import operator, robots, rollout
from cmpjax.sim.backends import make_backend
from cmpjax.sim.tasks.fixed_pose import FixedPose


def test_point_jacobian_matches_mujoco_on_every_link(rng):
    spec, info = robots.robot_spec("fr3")
    m = spec.compile()
    d = mujoco.MjData(m)
    for _ in range(3):
        q = rng.uniform(np.array(robots.FR3_Q_MIN), np.array(robots.FR3_Q_MAX))
        d.qpos[:7] = q
        mujoco.mj_forward(m, d)
        for link in range(1, 8):
            point = rng.normal(size=3) * 0.05
            J, x = dh.point_jacobian(robots.FR3_DH, jnp.asarray(q), link, jnp.asarray(point))
            b = m.body(f"fr3_link{link}").id
            x_mj = d.xpos[b] + d.xmat[b].reshape(3, 3) @ point
            jp = np.zeros((3, m.nv))
            mujoco.mj_jac(m, d, jp, None, x_mj, b)
            np.testing.assert_allclose(x, x_mj, atol=1e-6)
            np.testing.assert_allclose(J, jp[:, :7], atol=1e-6)


def test_force_profile_rises_holds_eases_near_the_target_and_lets_go():
    p = operator.operator_params(link=5, point=[0, 0, 0], direction=[0, 2.0, 0], distance=0.05, force=20.0,
                                 t_start=0.5, ramp_s=0.3, tremor=0.05)
    step = jax.jit(operator.step)
    s = operator.init(p, jnp.zeros(3))
    out = []
    for t in np.arange(0.0, 3.0, 0.01):
        moved = 0.05 * np.clip((t - 1.0) / 1.0, 0.0, 1.2)             # the TCP follows, 5 cm by t = 2 s
        s, f, intent = step(p, s, jnp.asarray(t, jnp.float32), jnp.array([0.0, moved, 0.0], jnp.float32))
        out.append((t, np.asarray(f), np.asarray(intent), float(s.t_release)))
    t = np.array([o[0] for o in out])
    fy = np.array([o[1][1] for o in out])
    assert np.abs(np.array([o[1] for o in out])[:, [0, 2]]).max() == 0.0     # along the meant direction only
    assert (fy[t < 0.5] == 0).all() and abs(fy[t == 0.65].max() - 10.0) < 1.5     # half way up the ramp
    plateau = fy[(t > 0.9) & (t < 1.55)]
    assert 20 * 0.95 - 1e-3 <= plateau.min() and plateau.max() <= 20 * 1.05 + 1e-3 and plateau.std() > 0.3
    # Easing off over the last 2 cm (moved 4 cm at t = 1.8 s: half the force), let go 5 mm short.
    assert abs(fy[np.isclose(t, 1.8)][0] / 20.0 - 0.5) < 0.06
    t_rel = out[-1][3]
    assert abs(t_rel - 1.9) < 0.015
    assert (fy[t > t_rel + 0.3 + 1e-6] == 0).all()
    intent = np.array([o[2] for o in out])
    assert not intent[:, [0, 2, 3, 4, 5]].any()
    on = intent[:, 1]
    assert on[(t > 0.6) & (t < 2.1)].all() and not on[t < 0.5].any() and not on[t > 2.4].any()


def test_bad_operator_parameters_are_named():
    kw = dict(link=5, point=[0, 0, 0], direction=[0, 1, 0], distance=0.05, force=20.0, t_start=0.5)
    with pytest.raises(ValueError, match="link must be an FR3 link"):
        operator.operator_params(**{**kw, "link": 9})
    with pytest.raises(ValueError, match="direction"):
        operator.operator_params(**{**kw, "direction": [0, 0, 0]})
    with pytest.raises(ValueError, match="force must be >= 0"):
        operator.operator_params(**{**kw, "force": -1.0})


def test_push_reaches_the_observer_on_every_touchable_link_and_moves_the_tcp():
    """One world per touchable link, the arm holding its pose at 300 N/m while pushed with 15 N
    along +y: the applied torque (the push's forces rebuilt from the logged TCP path, mapped by
    MuJoCo-checked Jacobians) is the robot's external torque at the next tick, and the momentum
    observer run on the logged mass matrix, bias, velocity and command converges to it."""
    task = FixedPose()
    links = operator.TOUCHABLE_LINKS
    B = len(links)
    ops = operator.sample_operators(jax.random.PRNGKey(0), B, [0.0, 1.0, 0.0], force=(15.0, 15.0),
                                    t_start=(0.3, 0.3), ramp_s=(0.3, 0.3), distance=(0.5, 0.5))
    ops = ops.replace(link=jnp.asarray(links, jnp.int32))
    be = make_backend("mujoco", task, n_threads=1)
    phys = task.sample_physics(jax.random.PRNGKey(0), B)
    obs0 = be.observe(be.reset(phys))
    ev0 = task.operator_event_state(ops, obs0)
    ip = impedance.impedance_params(task.robot_info, control_dt=task.control_dt)

    def hold(es, plan, obs, wrench, t, key):
        r = obs.robot
        ref = impedance.impedance_ref(es[0], es[1], 300.0 * jnp.eye(3), 30.0 * jnp.eye(3))
        return es, ref, {"tau_ext": r.tau_ext, "mass": r.mass, "bias": r.bias, "qd": r.qd, "q": r.q}

    res = rollout.rollout(be, task, phys, lambda ps, o, k: (ps, ()), hold, key=jax.random.PRNGKey(0),
                          impedance_params=ip, executor_state0=(obs0.robot.tcp_pos, obs0.robot.tcp_quat),
                          states_batched=True, event_state0=ev0, log_every=1, duration_s=2.4)
    lg, aux = res.log, res.log.aux
    # The operator's force at every tick, rebuilt from the logged times and TCP path.
    f, _ = jax.vmap(operator.replay)(ops, ev0[1], lg.time, lg.tcp_pos)                          # (B, T, 3)
    tau_push = np.asarray(jax.vmap(jax.vmap(operator.joint_torque, in_axes=(None, 0, 0)))(ops, aux["q"], f))
    tau_ext = np.asarray(aux["tau_ext"])
    np.testing.assert_allclose(tau_ext[:, 1:], tau_push[:, :-1], atol=2e-3)     # held over the tick
    assert (np.linalg.norm(tau_push, axis=-1).max(1) > 1.0).all()                # every link felt it
    # The momentum observer (eq. 8) on the logged quantities, tau_prev = the previous command.
    obs_p = observer.make_params(50.0, task.control_dt, n=7)
    s = jax.vmap(lambda m, b, v: observer.init(obs_p, m, b, v))(aux["mass"][:, 0], aux["bias"][:, 0], aux["qd"][:, 0])
    inputs = observer.Inputs(mass=aux["mass"][:, 1:], bias=aux["bias"][:, 1:], qd=aux["qd"][:, 1:],
                             tau_prev=jnp.asarray(lg.tau)[:, :-1])
    swap = lambda x: jnp.swapaxes(x, 0, 1)
    _, r = jax.lax.scan(lambda st, inp: jax.vmap(lambda a, b: observer.step(obs_p, a, b))(st, inp), s,
                        jax.tree_util.tree_map(swap, inputs))
    r = np.asarray(swap(r))                                                        # (B, T - 1, 7): ticks 1..T-1
    # The observer's documented response: a first-order low-pass of the external torque at rate
    # K_o, r_k = r_{k-1} + K_o dt (tau_ext,{k-1} - r_{k-1}) (it smooths the push's 8-12 Hz tremor).
    a = 50.0 * task.control_dt
    expect = np.asarray(jax.lax.scan(lambda rr, u: (rr + a * (u - rr),) * 2, jnp.zeros((B, 7)),
                                     jnp.swapaxes(jnp.asarray(tau_push[:, :-1]), 0, 1))[1]).swapaxes(0, 1)
    t = np.asarray(lg.time[0, 1:])
    plateau = (t > 0.8) & (t < 2.2)
    err = np.linalg.norm(r[:, plateau] - expect[:, plateau], axis=-1)
    assert (err < 0.03 * np.linalg.norm(expect[:, plateau], axis=-1) + 0.02).all(), err.max()
    # A push on a stable compliant arm moves its contact point along the force (positive work), and
    # pushed at the wrist (links 6, 7) the TCP follows the way the person means.
    x = jax.vmap(lambda p, q: jax.vmap(operator.contact_point, in_axes=(None, 0))(p, q))(ops, aux["q"][:, [0, -1]])
    assert (np.asarray(x[:, 1, 1] - x[:, 0, 1]) > 1e-3).all()
    dy = np.asarray(lg.tcp_pos[:, -1, 1] - lg.tcp_pos[:, 0, 1])
    assert (dy[np.isin(links, (6, 7))] > 0.01).all()
