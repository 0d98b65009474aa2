"""Backends: mujoco vs mjx parity on a short scripted contact rollout, per-world physics, and a
diverging world that is flagged and frozen while the rest of the batch goes on."""
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cmpjax.control import impedance as imp
from cmpjax.geometry import quaternion
from cmpjax.sim import robots, rollout as ro
from cmpjax.sim.backends import default_kind, make_backend
from cmpjax.sim.tasks.base import FreeSpaceTask
from cmpjax.sim.types import REASON_DIVERGED, REASON_NAN

B = 3
TASK = FreeSpaceTask("tool", floor=True, tracked_joints=robots.TOOL_JOINTS[:3], robot_kwargs=dict(pos=(0.0, 0.0, 0.03)))


def _physics(n=B):
    phys = TASK.sample_physics(jax.random.PRNGKey(0), n)
    m = TASK.build_spec().compile()
    mass = np.tile(m.body_mass, (n, 1))
    mass[1, m.body("tool").id] *= 2.0               # world 1: carriage twice as heavy
    push = np.zeros((n, 3))
    push[2, 0] = 1e9                                # world 2: absurd force -> diverges
    return phys.replace(model={"body_mass": jnp.asarray(mass, jnp.float32)}, extra={"joint_torque": jnp.asarray(push)})


def _scripted(backend, duration=0.2, n=B, **kw):
    """Press the finger 1 cm into the floor while sliding 2 cm sideways (a ramped reference)."""
    phys = _physics(n)
    start = jnp.array([0.0, 0.0, 0.03])

    def executor(es, plan, obs, wrench, t, key):
        s = jnp.clip(obs.time / 0.05, 0.0, 1.0)
        pos = start + s * jnp.array([0.02, 0.0, -0.04])
        return es, imp.impedance_ref(pos, jnp.array([0.0, 1.0, 0.0, 0.0]), jnp.diag(jnp.array([800.0, 800.0, 1500.0])), 10.0)

    return ro.rollout(backend, TASK, phys, lambda ps, o, k: (ps, ()), executor, key=jax.random.PRNGKey(2),
                      impedance_params=imp.impedance_params(TASK.robot_info), duration_s=duration, log_every=5,
                      scan=False, **kw)


@pytest.fixture(scope="module")
def cpu_result():
    return _scripted(make_backend("mujoco", TASK, n_threads=2))


def test_diverging_world_is_flagged_and_batch_continues(cpu_result):
    res = cpu_result
    np.testing.assert_array_equal(res.failed, [False, False, True])
    assert int(res.reason[2]) == REASON_DIVERGED
    assert not res.log.failed[2, 0] and res.log.failed[2, -1]
    np.testing.assert_allclose(res.final_obs.time[:2], 0.2, atol=1e-9)   # the others ran to the end
    assert float(res.final_obs.time[2]) < 0.01                            # frozen right away
    assert np.all(np.isfinite(res.log.tcp_pos)) and np.all(np.isfinite(res.log.tau))
    # Contact happened and the heavier carriage lags behind the light one.
    assert np.all(res.log.contact_force[:2, -1, 0] > 1.0)
    assert np.abs(res.log.tcp_pos[0, 4] - res.log.tcp_pos[1, 4]).max() > 1e-4


def test_nan_world_at_reset_flagged():
    be = make_backend("mujoco", TASK, n_threads=1)
    phys = TASK.sample_physics(jax.random.PRNGKey(0), 2)
    phys = phys.replace(qpos0=phys.qpos0.at[1, 0].set(jnp.nan))
    w = be.reset(phys)
    np.testing.assert_array_equal(be.status(w).failed, [False, True])
    assert int(be.status(w).reason[1]) == REASON_NAN
    be.step_control(w, np.array([[0, 0, 0, 0, 0, 0], [np.nan] * 6]))
    assert np.all(np.isfinite(np.asarray(be.observe(w).robot.tcp_pos[0])))
    with pytest.raises(ValueError, match="body_mas"):
        be.reset(phys.replace(model={"body_mas": jnp.zeros((2, 3))}))
    with pytest.raises(ValueError, match="backend kind"):
        make_backend("bullet", TASK)
    assert default_kind() == "mujoco"   # the CPU test machine


def test_backend_parity_mujoco_vs_mjx(cpu_result):
    """0.2 s of contact-rich scripted control; float32 MJX vs float64 C MuJoCo."""
    mjx_be = make_backend("mjx", TASK, compiler_options={"xla_backend_optimization_level": 0})
    res = _scripted(mjx_be)
    ref = cpu_result
    np.testing.assert_array_equal(res.failed, ref.failed)
    assert int(res.reason[2]) == REASON_DIVERGED
    np.testing.assert_allclose(res.log.tcp_pos[:2], ref.log.tcp_pos[:2], atol=5e-4)
    # q and -q are the same rotation (the tool points straight down: w ~ 0, the sign is arbitrary).
    assert float(jnp.max(quaternion.distance(res.log.tcp_quat[:2], ref.log.tcp_quat[:2]))) < 5e-3
    np.testing.assert_allclose(res.log.contact_force[:2, -5:], ref.log.contact_force[:2, -5:], rtol=0.05, atol=0.2)
    np.testing.assert_allclose(res.log.wrench[:2, -5:, 2], ref.log.wrench[:2, -5:, 2], rtol=0.05, atol=0.2)


def _flatten(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(tree)]


def test_worker_processes_match_threads_bit_for_bit(cpu_result):
    """parallel="process" steps the same worlds in spawned processes over a shared buffer: the same
    per-world masses, the same diverging world, the same floats as the thread pool."""
    be = make_backend("mujoco", TASK, n_threads=2, parallel="process")
    try:
        res = _scripted(be)
    finally:
        be.close()
    np.testing.assert_array_equal(res.failed, cpu_result.failed)
    np.testing.assert_array_equal(res.reason, cpu_result.reason)
    for a, b in zip(_flatten(res.log), _flatten(cpu_result.log)):
        np.testing.assert_array_equal(a, b)


@pytest.mark.parametrize("parallel", ["thread", "process", "rollout"])
def test_pipelined_loop_matches_the_plain_loop(parallel):
    """``pipeline=True`` steps one half of the batch (``start_step``) while it computes the other
    half's controls: every world's log, final observation and health equal the plain loop's, float
    for float, with the heavy world in the first half and the diverging one in the second."""
    be = make_backend("mujoco", TASK, n_threads=2, parallel=parallel)
    try:
        plain, piped = (_scripted(be, duration=0.1, n=4, pipeline=p) for p in (False, True))
        w = be.reset(_physics(4))
        pending = be.start_step(w, np.zeros((2, len(TASK.robot_info.actuators))), rows=slice(0, 2))
        with pytest.raises(RuntimeError, match="still in flight"):
            be.start_step(w, np.zeros((2, len(TASK.robot_info.actuators))), rows=slice(2, 4))
        pending.wait()
    finally:
        be.close()
    assert int(piped.reason[2]) == REASON_DIVERGED and not np.asarray(piped.failed)[[0, 1, 3]].any()
    for a, b in zip(_flatten(piped), _flatten(plain)):
        np.testing.assert_array_equal(a, b)
    with pytest.raises(ValueError, match="even batch"):
        _scripted(make_backend("mujoco", TASK, n_threads=1), duration=0.02, pipeline=True)


def test_worker_module_imports_neither_jax_nor_flax():
    """The worker processes import only ``mujoco_worlds``; pulling JAX in would cost ~2 s a start."""
    code = ("import sys, cmpjax.sim.backends.mujoco_worlds; "
            "print(sorted(m for m in ('jax', 'flax', 'jaxlib') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_worker_processes_refuse_stale_worlds_and_report_a_dead_worker(tmp_path):
    with pytest.raises(ValueError, match="parallel"):
        make_backend("mujoco", TASK, n_threads=2, parallel="fork")
    be = make_backend("mujoco", TASK, n_threads=2, parallel="process")
    procs = list(be._procs._procs)
    try:
        phys = TASK.sample_physics(jax.random.PRNGKey(0), 3)
        old = be.reset(phys)
        new = be.reset(phys)
        with pytest.raises(ValueError, match="earlier reset"):
            be.step_control(old, np.zeros((3, 6)))
        be.step_control(new, np.zeros((3, 6)))
        assert float(be.observe(new).time[0]) > 0.0
        procs[1].kill()
        procs[1].wait()
        with pytest.raises(RuntimeError, match="worker process 1 .* died"):
            be.step_control(new, np.zeros((3, 6)))
    finally:
        be.close()
    assert all(p.poll() is not None for p in procs)


def test_mjx_backend_functions_with_compiler_options_compose_inside_jit():
    """JAX refuses ``compiler_options`` on a nested jit; the backend's jitted methods must still work
    inside a user's (or ``sim.rollout``'s) jit, and at top level with the options."""
    from cmpjax.sim.backends.mjx import DEEP_TREE_OPTIONS, _jit
    f = _jit(lambda x: jnp.sin(x) * 2.0, DEEP_TREE_OPTIONS)
    x = jnp.linspace(0.0, 1.0, 4)
    np.testing.assert_allclose(f(x), 2.0 * np.sin(np.asarray(x)), rtol=1e-6)
    outer = jax.jit(lambda y: f(y) + 1.0, compiler_options=DEEP_TREE_OPTIONS)
    np.testing.assert_allclose(outer(x), 2.0 * np.sin(np.asarray(x)) + 1.0, rtol=1e-6)
    with pytest.raises(ValueError, match="compiler_options"):
        plain = jax.jit(lambda y: jnp.sin(y), compiler_options=DEEP_TREE_OPTIONS)
        jax.jit(lambda y: plain(y))(x)


def test_level_barriers_are_automatic_for_deep_trees_and_reach_the_compiled_step():
    import mujoco
    from cmpjax.sim.backends.mjx import MjxBackend, tree_depth
    from cmpjax.sim.tasks import get_task
    fr3_task = get_task("boxflip_fr3")
    fr3 = fr3_task.build_spec().compile()
    # world > fr3_link0 > fr3_link1 .. fr3_link7 > fr3_tool
    assert tree_depth(fr3) == 9
    chain = mujoco.MjModel.from_xml_string(
        "<mujoco><worldbody><body><joint/><geom size='.1'/><body><joint/><geom size='.1'/></body></body>"
        "</worldbody></mujoco>")
    assert tree_depth(chain) == 2
    fr3_be, tool_be = make_backend("mjx", fr3_task), make_backend("mjx", TASK)
    assert isinstance(tool_be, MjxBackend)
    assert fr3_be.level_barriers and not tool_be.level_barriers
    assert fr3_be.compiler_options is None
    worlds = tool_be.reset(TASK.sample_physics(jax.random.PRNGKey(0), 1))
    ctrl = jnp.zeros((1, len(tool_be.index.arm_act)))
    hlo = lambda be: jax.jit(be.step_control).lower(worlds, ctrl).as_text()
    assert "optimization_barrier" not in hlo(tool_be)
    assert "optimization_barrier" in hlo(make_backend("mjx", TASK, level_barriers=True))
    with pytest.raises(ValueError, match="compiler_options"):
        make_backend("mjx", TASK, compiler_options="fast")
    with pytest.raises(ValueError, match="level_barriers"):
        make_backend("mjx", TASK, level_barriers="maybe")


def test_tree_level_barriers_keep_mjx_kinematics_and_its_gradient():
    """A 6-hinge chain under ``tree_level_barriers``: body positions equal C MuJoCo's
    ``mj_kinematics``, the tip's gradient equals central differences of C MuJoCo; outside the
    context the traced graph has no barrier."""
    import mujoco
    from mujoco import mjx
    from cmpjax.sim.backends.mjx import tree_level_barriers
    bodies = "".join('<body pos="0 0 .1"><joint type="hinge" axis="0 1 0"/><geom size=".02"/>' for _ in range(6))
    m = mujoco.MjModel.from_xml_string(f"<mujoco><worldbody>{bodies}{'</body>' * 6}</worldbody></mujoco>")
    mx = mjx.put_model(m)
    dx = mjx.make_data(mx)
    q = np.linspace(0.1, 0.6, 6)

    def tip_x(qq, barriers=True):
        with tree_level_barriers(barriers):
            return mjx.kinematics(mx, dx.replace(qpos=qq)).xpos[-1, 0]

    def c_xpos(qq):
        d = mujoco.MjData(m)
        d.qpos[:] = qq
        mujoco.mj_kinematics(m, d)
        return d.xpos.copy()

    with tree_level_barriers():
        xpos = jax.jit(lambda qq: mjx.kinematics(mx, dx.replace(qpos=qq)).xpos)(jnp.asarray(q))
    np.testing.assert_allclose(xpos, c_xpos(q), atol=1e-5)
    eps = 1e-5
    fd = [(c_xpos(q + eps * e)[-1, 0] - c_xpos(q - eps * e)[-1, 0]) / (2 * eps) for e in np.eye(6)]
    np.testing.assert_allclose(jax.grad(tip_x)(jnp.asarray(q)), fd, atol=1e-4)
    assert "optimization_barrier" in jax.jit(tip_x).lower(jnp.asarray(q)).as_text()
    assert "optimization_barrier" not in jax.jit(lambda qq: tip_x(qq, False)).lower(jnp.asarray(q)).as_text()


def test_experts_run_refuses_n_threads_with_a_built_backend():
    from cmpjax.sim import experts
    be = make_backend("mujoco", TASK, n_threads=1)
    try:
        with pytest.raises(ValueError, match="n_threads"):
            experts.run(TASK, "nominal", TASK.sample_physics(jax.random.PRNGKey(0), 1), experts.Hold(),
                        backend=be, n_threads=2)
    finally:
        be.close()
