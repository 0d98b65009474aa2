"""uMPC-ART's assembly scenes (cmpjax.sim.tasks.assembly): each fixture's and part's geometry
against MuJoCo's own ray casts, and the physics a clearance and a goal error make (the expert's
success in every condition, and the do-nothing failure, are in test_task_registry.py)."""
import math

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

from cmpjax.sim import experts, robots
from cmpjax.sim.tasks import assembly as ph
from cmpjax.sim.tasks import assembly_parts as ap


def _ray(m, d, origin, direction, geomgroup=None, exclude=-1):
    gid = np.zeros(1, np.int32)
    dist = mujoco.mj_ray(m, d, np.asarray(origin, float), np.asarray(direction, float), geomgroup, 1, exclude, gid)
    return dist, int(gid[0])


@pytest.mark.parametrize("peg", ["cyl8", "cyl16"])
def test_hole_and_peg_radii_and_the_chamfer_match_the_design(peg):
    """Rays from the hole's axis hit its walls at (diameter + clearance) / 2 in every direction (the
    faces are tangent, so at most 1/cos(pi/8) of that between them), 45 deg chamfer above; rays
    toward the peg's axis hit its prism within its corners' circle."""
    task = ph.Assembly(peg)
    m = task.model()
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    mujoco.mj_forward(m, d)
    R = task.hole_radius
    axis = np.array([ph.HOLE_XY[0], ph.HOLE_XY[1], ph.HOLE_TOP])
    peg_body = m.body("part").id
    for k, ang in enumerate(np.linspace(0.0, 2 * math.pi, 24, endpoint=False)):
        u = np.array([math.cos(ang), math.sin(ang), 0.0])
        dist, _ = _ray(m, d, axis - [0, 0, 0.012], u, exclude=peg_body)
        assert R - 1e-6 <= dist <= R / math.cos(math.pi / ap.HOLE_FACES) + 1e-6, (k, dist, R)
        if k % 3 == 0:                                   # at a face centre: exactly R, and R + the chamfer's depth above
            assert abs(dist - R) < 1e-6
            for z in (0.25e-3, 0.5e-3, 0.75e-3):
                dz, _ = _ray(m, d, axis - [0, 0, z], u, exclude=peg_body)
                assert abs(dz - (R + ap.CHAMFER - z)) < 2e-5, (z, dz)
    # The peg (at the start pose, hanging from its grasp) seen from outside, 2 mm above its tip.
    adr = [m.jnt_qposadr[m.joint(j).id] for j in ("fr3_joint1", "fr3_joint2", "fr3_joint3", "fr3_joint4",
                                                   "fr3_joint5", "fr3_joint6", "fr3_joint7")]
    d.qpos[adr] = task.start_q()
    mujoco.mj_forward(m, d)
    tip = d.site_xpos[m.site("tcp").id]
    for ang in np.linspace(0.0, math.pi, 7):
        u = np.array([math.cos(ang), math.sin(ang), 0.0])
        dist, gid = _ray(m, d, tip + [0, 0, 0.002] + 0.05 * u, -u)
        assert gid == m.geom("prong0").id
        r = 0.05 - dist
        assert task.diameter / 2 * math.cos(math.pi / (2 * ap.HOLE_FACES)) - 1e-6 <= r <= task.diameter / 2 + 1e-6


def test_bad_scene_arguments_are_named():
    with pytest.raises(ValueError, match="part must be one of"):
        ph.Assembly("cyl10")
    with pytest.raises(ValueError, match="clearance must be in"):
        ph.Assembly("cyl8", clearance=0.01)
    with pytest.raises(ValueError, match="condition must be one of"):
        ph.Assembly("cyl8").sample_physics(jax.random.PRNGKey(0), 1, "hard")


def _worlds(task, errors):
    """Nominal worlds (random starts around the known goal) with the true hole ``errors (n, 2)`` m from it."""
    phys = task.sample_physics(jax.random.PRNGKey(0), len(errors), "nominal")
    m = task.model()
    err = np.asarray(errors, np.float32)
    bp = np.asarray(phys.model["body_pos"]).copy()
    bp[:, m.body("fixture").id, :2] = np.asarray(ph.HOLE_XY, np.float32) + err
    return phys.replace(model={**phys.model, "body_pos": jnp.asarray(bp)})


def _blind(task, phys, duration_s=3.0):
    """The insertion aimed at the known goal (not the true hole)."""
    ex = experts.PegExpert(task)
    obs0 = experts.initial_obs(task, "nominal", phys)
    s0 = jax.vmap(ex.init_at)(obs0, task.known_goal(phys))
    return experts.run(task, "nominal", phys, ex, state0=s0, duration_s=duration_s)


def test_a_goal_error_beyond_the_chamfer_defeats_a_blind_insertion_unless_the_hole_is_loose():
    """0.5 mm clearance: a blind insertion at the known goal goes in when the goal is right and lands
    on the hole's top 2.5 mm off (outside the 1 mm chamfer), pressing there (a jam, not a timeout);
    the same error in a 6 mm clearance hole goes in."""
    tight = ph.Assembly("cyl12")
    res = _blind(tight, _worlds(tight, [[0.0, 0.0], [0.0025, 0.0]]))
    ok, names = tight.trial_outcomes(res)
    assert list(ok) == [True, False], names
    assert names[1] == "jam"
    assert float(jax.vmap(tight.depth)(res.final_obs)[1]) < 0.002           # stopped at the top face
    loose = ph.Assembly("cyl12", clearance=0.006)
    ok, names = loose.trial_outcomes(_blind(loose, _worlds(loose, [[0.0025, 0.0]])))
    assert list(ok) == [True], names


def test_an_interference_fit_jams_the_expert_and_the_grasp_gives():
    """A peg 0.3 mm wider than its hole stops on the chamfer although aimed at the true hole (its
    full-width section where the chamfer narrows to it, 0.15 mm above the chamfer's foot, its own
    chamfer below that); the push reaches the sensed wrench (the robot feels the hole through the
    compliant grasp)."""
    task = ph.Assembly("cyl12", clearance=-0.0003)
    phys = _worlds(task, [[0.0, 0.0]])
    res = experts.run(task, "nominal", phys, experts.PegExpert(task), duration_s=3.0)
    ok, names = task.trial_outcomes(res)
    assert names == ["jam"], names
    depth = float(jax.vmap(task.depth)(res.final_obs)[0])
    np.testing.assert_allclose(depth, ap.CHAMFER - 0.00015 + ap.PEG_CHAMFER, atol=1e-4)
    f_contact = float(res.final_obs.contact_force[0, 0])
    f_sensed = float(res.log.wrench[0, -1, 2])
    # The normal forces act on the 45 deg chamfer: their vertical part is what the wrist feels.
    assert f_contact > 3.0 and abs(f_sensed - f_contact / math.sqrt(2.0)) < 0.15 * f_contact, (f_contact, f_sensed)


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="the backends part on the chamfer (2026-12-22, 4:43 on 2 CPU cores): from "
                   "the first contact (0.19 s) mjx's peg stops higher, up to 1.3 mm by 0.4 s; the convex mesh-box "
                   "contacts differ between the engines (docs/results/umpc_art_peg_scene.md)")
def test_mjx_matches_mujoco_on_the_chamfer():
    """The scene on both backends (the Python loop of jitted ticks): the peg starts at the hover
    point above the known goal, the true hole 0.8 mm off, and slides down the chamfer: same TCP
    path to 0.1 mm and the same contact force to 1 N (the convex mesh-box contacts of each engine).
    XLA's fusion off for the deep tree, as in test_tasks_boxflip's FR3 parity test."""
    from cmpjax.control import impedance
    from cmpjax.sim import backends, robots, rollout
    from cmpjax.sim.backends.mjx import DEEP_TREE_OPTIONS
    task = ph.Assembly("cyl12")
    phys = _worlds(task, [[0.0008, 0.0]])
    m = task.model()
    adr = [m.jnt_qposadr[m.joint(j).id] for j in robots.FR3_JOINTS]
    q = robots.solve_ik(m, robots.fr3_info(tool="none"), [ph.HOLE_XY[0], ph.HOLE_XY[1], ph.HOLE_TOP + 0.003],
                        ph.Q_DOWN, q0=task.start_q())
    phys = phys.replace(qpos0=phys.qpos0.at[:, np.asarray(adr)].set(jnp.asarray(q, jnp.float32)))
    ex = experts.PegExpert(task)
    out, opts = {}, {"mujoco": {}, "mjx": {"compiler_options": DEEP_TREE_OPTIONS}}   # fusion off: the deep tree
    for kind in ("mujoco", "mjx"):
        be = backends.make_backend(kind, task, **opts[kind])
        s0 = jax.vmap(ex.init_at)(be.observe(be.reset(phys)), task.known_goal(phys))
        out[kind] = rollout.rollout(be, task, phys, lambda ps, o, k: (ps, ()), lambda es, p, obs, w, t, k: ex.step(es, obs, w),
                                    key=jax.random.PRNGKey(0), executor_state0=s0, states_batched=True,
                                    impedance_params=impedance.impedance_params(task.robot_info, control_dt=task.control_dt),
                                    duration_s=0.4, scan=False)
    a, b = out["mujoco"], out["mjx"]
    assert float(a.log.contact_force[0, -1, 0]) > 1.0                  # on the chamfer
    np.testing.assert_allclose(np.asarray(b.log.tcp_pos), np.asarray(a.log.tcp_pos), atol=1e-4)
    np.testing.assert_allclose(np.asarray(b.log.contact_force), np.asarray(a.log.contact_force), atol=1.0)


def test_goal_errors_of_each_condition():
    """The true hole lies within the jitter of the known goal (nominal), 1-3 mm from it (uncertain)
    and 3-5 mm from it (far), in every direction; the start is within its offset of the known goal."""
    task = ph.Assembly("cyl8")
    hole = task.model().body("fixture").id
    for cond, (lo, hi) in (("nominal", (0.0, task.hole_jitter * math.sqrt(2))), ("uncertain", task.goal_error),
                           ("far", task.far_goal_error)):
        phys = task.sample_physics(jax.random.PRNGKey(2), 24, cond)
        err = np.asarray(phys.model["body_pos"])[:, hole, :2] - np.asarray(task.known_goal(phys))[:, :2]
        dist = np.linalg.norm(err, axis=-1)
        assert (dist >= lo - 1e-7).all() and (dist <= hi + 1e-7).all(), (cond, dist)
        assert np.ptp(np.arctan2(err[:, 1], err[:, 0])) > math.pi
    with pytest.raises(ValueError, match=r"one of \('nominal', 'uncertain', 'far'"):
        task.sample_physics(jax.random.PRNGKey(0), 1, "farther")


# ------------------------------------------------------------------------------------------------
# The other fixtures and parts: plates with square holes, shafts, rings, plugs
# ------------------------------------------------------------------------------------------------
def _at_start(task):
    m = task.model()
    d = mujoco.MjData(m)
    d.qpos[:] = m.qpos0
    d.qpos[[m.jnt_qposadr[m.joint(j).id] for j in robots.FR3_JOINTS]] = task.start_q()
    mujoco.mj_forward(m, d)
    return m, d


def test_plate_rects_tile_the_plate_less_its_holes():
    """Random points: inside exactly one rectangle when outside every hole, in none inside one."""
    holes, half, ext = ((-0.0095, -0.004), (0.0095, -0.004), (0.0, 0.008)), 0.00275, 0.04
    rects = np.array(ap.plate_rects(holes, half, ext))
    p = np.random.default_rng(0).uniform(-ext, ext, (20000, 2))
    inside = ((rects[:, 0] < p[:, :1]) & (p[:, :1] < rects[:, 1]) & (rects[:, 2] < p[:, 1:]) & (p[:, 1:] < rects[:, 3])).sum(1)
    in_hole = np.any([(np.abs(p - h) < half).all(1) for h in holes], axis=0)
    np.testing.assert_array_equal(inside, np.where(in_hole, 0, 1))


@pytest.mark.parametrize("part", ["sq12", "plug3"])
def test_plate_holes_are_square_and_the_plate_is_closed_elsewhere(part):
    """Rays from each hole's axis hit its walls at (size + clearance) / 2 along the axes and
    sqrt(2) times that along the diagonals, with the chamfer above; rays down onto the plate hit its
    top face everywhere off the holes and their chamfers, and go deeper in the holes."""
    task = ph.Assembly(part)
    m, d = _at_start(task)
    h = task.hole_radius
    body = m.body("part").id
    top = np.array([ph.HOLE_XY[0], ph.HOLE_XY[1], ph.HOLE_TOP])
    for x, y in task.spec.prongs:
        axis = top + [x, y, -0.012]
        for ang in np.arange(8) * math.pi / 4:
            u = np.array([math.cos(ang), math.sin(ang), 0.0])
            dist, _ = _ray(m, d, axis, u, exclude=body)
            want = h / max(abs(u[0]), abs(u[1]))
            assert abs(dist - want) < 1e-6, (ang, dist, want)
        dz, _ = _ray(m, d, top + [x, y, -0.0005], np.array([1.0, 0.0, 0.0]), exclude=body)
        assert abs(dz - (h + ap.CHAMFER - 0.0005)) < 2e-5
    rng = np.random.default_rng(1)
    for p in rng.uniform(-0.035, 0.035, (200, 2)):
        gap = min(np.abs(p - np.asarray(c)).max() for c in task.spec.prongs) - h
        dist, _ = _ray(m, d, top + [p[0], p[1], 0.01], np.array([0.0, 0.0, -1.0]), exclude=body)
        if gap > ap.CHAMFER + 1e-4:
            assert abs(dist - 0.01) < 1e-6, (p, dist)
        elif gap < 0:
            assert dist > 0.01 + ap.HOLE_DEPTH - 1e-6, (p, dist)


@pytest.mark.parametrize("part", ["gear40", "disc"])
def test_shaft_and_ring_radii_match_the_design(part):
    """Rays toward the shaft's axis hit it within its corners' circle (16 sides); rays from the held
    ring's axis, inside its bore, hit the ring at (shaft + clearance) / 2 up to 1/cos(pi/8) of that;
    the ring's mass is the part's."""
    task = ph.Assembly(part)
    m, d = _at_start(task)
    r, R = task.diameter / 2, task.hole_radius
    top = np.array([ph.HOLE_XY[0], ph.HOLE_XY[1], ph.HOLE_TOP])
    tip = d.site_xpos[m.site("tcp").id]
    for ang in np.linspace(0.0, 2 * math.pi, 12, endpoint=False) + 0.13:   # off the prism's edges
        u = np.array([math.cos(ang), math.sin(ang), 0.0])
        dist, gid = _ray(m, d, top + [0, 0, -0.007] + 0.2 * u, -u)
        assert gid == m.geom("shaft").id
        assert r * math.cos(math.pi / (2 * ap.HOLE_FACES)) - 1e-6 <= 0.2 - dist <= r + 1e-6
        dist, gid = _ray(m, d, tip + [0, 0, task.spec.thickness / 2], u)
        assert m.geom_bodyid[gid] == m.body("part").id
        assert R - 1e-6 <= dist <= R / math.cos(math.pi / ap.HOLE_FACES) + 1e-6, (ang, dist, R)
    np.testing.assert_allclose(m.body_subtreemass[m.body("part").id], task.spec.mass, rtol=1e-6)


def test_yaw_error_only_where_the_yaw_matters():
    """Off nominal, a plug's socket and a square hole turn up to yaw_error about the vertical; a round
    hole is not turned, and its worlds are the draws they always were (no body_quat override)."""
    for name, turned in (("plug2", True), ("sq8", True), ("cyl8", False), ("gear20", False)):
        task = ph.Assembly(name)
        phys = task.sample_physics(jax.random.PRNGKey(2), 16, "uncertain")
        assert ("body_quat" in phys.model) == turned, name
        assert ("grasp_rz" in task.sensors.tracked_joints) == turned, name
        if turned:
            q = np.asarray(phys.model["body_quat"])[:, task.model().body("fixture").id]
            yaw = 2 * np.arctan2(q[:, 3], q[:, 0])
            assert np.abs(yaw).max() <= task.yaw_error + 1e-6 and np.abs(yaw).max() > 0.5 * task.yaw_error
            nominal = task.sample_physics(jax.random.PRNGKey(2), 4, "nominal")
            np.testing.assert_allclose(np.asarray(nominal.model["body_quat"])[:, task.model().body("fixture").id],
                                       [[1.0, 0.0, 0.0, 0.0]] * 4)


@pytest.mark.parametrize("part, loose", [("gear40", 0.006), ("plug3", 0.004)])
def test_a_goal_error_beyond_the_chamfer_defeats_a_blind_ring_and_plug_unless_loose(part, loose):
    """The blind insertion at the known goal: the ring goes onto its shaft and the plug (its socket
    turned 3 deg, which the chamfers and the grasp's yaw absorb) into its socket when the goal is
    right, and each lands on the mating face 2.5 mm off, pressing there (a jam); with a ``loose``
    clearance (4-6 mm) the same error goes in."""
    def run(task, errors):
        phys = _worlds(task, errors)
        if task.spec.yaw_matters:
            bq = np.asarray(phys.model["body_quat"]).copy()
            bq[:, task.model().body("fixture").id] = [math.cos(math.radians(1.5)), 0.0, 0.0, math.sin(math.radians(1.5))]
            phys = phys.replace(model={**phys.model, "body_quat": jnp.asarray(bq)})
        return task.trial_outcomes(_blind(task, phys))[1]
    assert run(ph.Assembly(part), [[0.0, 0.0], [0.0, 0.0025]]) == ["success", "jam"]
    assert run(ph.Assembly(part, clearance=loose), [[0.0, 0.0025]]) == ["success"]
