"""Sweep building blocks (grid, per-world physics edits, summaries) and the sharded batch: on 4
forced CPU devices the mjx sweep batch gives the same per-trial results as on one device."""
import json
import os
import subprocess
import sys
import textwrap
import types

import jax
import numpy as np
import pytest

from cmpjax.eval import sweep
from cmpjax.eval.metrics import wilson_interval
from cmpjax.sim import sharding
from cmpjax.sim.tasks import get_task


def test_expand_grid_order_and_errors():
    cells = sweep.expand_grid({"object_mass_scale": [1, 5], "friction_scale": [0.5, 1.0, 2.0]})
    assert len(cells) == 6
    assert cells[0] == {"object_mass_scale": 1, "friction_scale": 0.5}
    assert cells[1] == {"object_mass_scale": 1, "friction_scale": 1.0}     # last variable fastest
    assert sweep.expand_grid({"condition": "heavy"}) == [{"condition": "heavy"}]
    with pytest.raises(ValueError, match="unknown sweep variable 'mass'"):
        sweep.expand_grid({"mass": [1]})
    with pytest.raises(ValueError, match="no values"):
        sweep.expand_grid({"friction_scale": []})


def test_apply_cell_edits_only_what_it_names():
    task = get_task("boxflip")
    m = task.model("nominal")
    phys = task.sample_physics(jax.random.PRNGKey(0), 3)
    out = sweep.apply_cell(task, m, phys, {"object_mass_scale": 5, "friction_scale": 0.5, "tool_offset_y": 0.01})
    box = m.body("box").id
    mass0, mass1 = np.asarray(phys.model["body_mass"]), np.asarray(out.model["body_mass"])
    np.testing.assert_allclose(mass1[:, box], 5 * mass0[:, box], rtol=1e-6)
    np.testing.assert_array_equal(np.delete(mass1, box, 1), np.delete(mass0, box, 1))
    np.testing.assert_allclose(np.asarray(out.model["body_inertia"])[:, box], 5 * np.asarray(phys.model["body_inertia"])[:, box], rtol=1e-6)
    fr = np.asarray(out.model["geom_friction"])
    np.testing.assert_allclose(fr[:, :, 0], np.broadcast_to(0.5 * m.geom_friction[None, :, 0], fr.shape[:2]), rtol=1e-6)
    np.testing.assert_allclose(fr[:, :, 1:], np.broadcast_to(m.geom_friction[None, :, 1:], fr[:, :, 1:].shape), rtol=1e-6)
    dq = np.asarray(out.qpos0) - np.asarray(phys.qpos0)
    ty = m.jnt_qposadr[m.joint("tool_y").id]
    np.testing.assert_allclose(dq[:, ty], 0.01, atol=1e-7)
    assert np.count_nonzero(np.abs(dq) > 1e-9) == 3
    with pytest.raises(ValueError, match="no free object body"):
        sweep.apply_cell(get_task("lego"), get_task("lego").model("nominal"),
                         get_task("lego").sample_physics(jax.random.PRNGKey(0), 1), {"object_mass_scale": 2})
    with pytest.raises(ValueError, match="friction_scale must be > 0"):
        sweep.apply_cell(task, m, phys, {"friction_scale": 0})


def test_summarize_and_marginal():
    cells = sweep.expand_grid({"object_mass_scale": [1, 5], "friction_scale": [0.5, 1.0]})
    s = np.zeros((4, 10), bool)
    s[0, :7] = s[1, :5] = s[2, :2] = True
    rows = sweep.summarize(cells, {"gipd": s})
    assert [r["k"] for r in rows] == [7, 5, 2, 0] and all(r["n"] == 10 for r in rows)
    lo, hi = wilson_interval(7, 10)
    assert rows[0]["lo"] == pytest.approx(float(lo)) and rows[0]["hi"] == pytest.approx(float(hi))
    assert sweep.marginal(rows, "object_mass_scale")["gipd"] == [(1, 12, 20), (5, 2, 20)]
    assert sweep.marginal(rows, "friction_scale")["gipd"] == [(0.5, 9, 20), (1.0, 5, 20)]
    with pytest.raises(ValueError, match="3 cells"):
        sweep.summarize(cells, {"dp": s[:3]})


def test_padded_size_and_shard_errors():
    four = types.SimpleNamespace(devices=np.empty(4))             # stand-in for a 4-device mesh
    assert [sharding.padded_size(n, four) for n in (1, 4, 5, 8)] == [4, 4, 8, 8]
    assert sharding.padded_size(5, None) == 5
    with pytest.raises(ValueError, match="6 worlds does not split over 4 devices; pad it to 8"):
        sharding.shard_worlds({"x": np.zeros((6, 2))}, four, 6)
    with pytest.raises(ValueError, match="at least one device"):
        sharding.world_mesh([])


_SHARDED = textwrap.dedent("""
    import dataclasses, json, sys, tempfile
    import jax, numpy as np
    from cmpjax.harness import config as hconfig
    from cmpjax.methods.gipd import sweep
    from cmpjax.methods.gipd.config import GIPDConfig, SweepConfig
    assert jax.device_count() == 4, jax.devices()
    cfg = hconfig.parse(GIPDConfig, None, ["backend=mjx", "episode_s=1.2"])
    scfg0 = hconfig.parse(SweepConfig, None, ["methods=[expert]", "seeds=[0]", "trials=1", "backend=mjx",
                                               "grid.object_mass_scale=[1,3,5]"])
    cells = sweep.grid_cells(scfg0)[0]
    out = {}
    for shard in (True, False):
        scfg = dataclasses.replace(scfg0, shard=shard)
        ctx = sweep.make_context(cfg, scfg, tempfile.mkdtemp(), lambda m: None)
        eps, n = sweep.rollout_cells(ctx, "expert", "nominal", cells, [0], 1)
        out[str(shard)] = dict(n=n, worlds=eps.n, success=eps.success[:n].tolist(),
                               reasons=eps.failure_reasons()[:n], tcp=eps.tcp_pos[:n].tolist(),
                               progress=eps.progress[:n].tolist(), wrench=eps.wrench[:n].tolist(),
                               devices=0 if ctx.mesh is None else int(ctx.mesh.devices.size))
    print("RESULT" + json.dumps(out))
""")


@pytest.mark.slow
def test_sharded_sweep_batch_matches_unsharded():
    """3 worlds (3 mass cells x 1 trial) padded to 4 over 4 CPU devices vs 3 on one device.

    Slow (~3 min of MJX compiles on 2 CPU cores, a fifth of the suite): ``python -m pytest -m slow``.
    The padding/mesh logic itself is covered by the fast tests above."""
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4")
    p = subprocess.run([sys.executable, "-c", _SHARDED], capture_output=True, text=True, env=env, timeout=900)
    assert p.returncode == 0, p.stderr[-3000:]
    line = next(l for l in p.stdout.splitlines() if l.startswith("RESULT"))
    res = json.loads(line[len("RESULT"):])
    sh, plain = res["True"], res["False"]
    assert sh["devices"] == 4 and plain["devices"] == 0
    assert sh["worlds"] == 4 and plain["worlds"] == 3 and sh["n"] == plain["n"] == 3
    assert sh["success"] == plain["success"] and sh["reasons"] == plain["reasons"]
    print("max |diff| tcp, progress, wrench:", *(np.abs(np.subtract(sh[k], plain[k])).max() for k in ("tcp", "progress", "wrench")))
    # Same worlds, keys and code; float32 results differ only in rounding (XLA fuses a per-device
    # batch of 1 differently from one batch of 3), which the contact solver amplifies to ~1e-5 m.
    np.testing.assert_allclose(sh["tcp"], plain["tcp"], atol=2e-4)
    np.testing.assert_allclose(sh["progress"], plain["progress"], atol=2e-3)
    # The sensed wrench is the most sensitive signal: an impact spike can move by one log frame
    # (lateral force samples then differ by a few N), so compare each world's time-mean wrench
    # (impulse / duration) per component.
    w_sh, w_pl = np.asarray(sh["wrench"]), np.asarray(plain["wrench"])
    np.testing.assert_allclose(w_sh.mean(1), w_pl.mean(1), atol=0.05)
    tcp = np.asarray(sh["tcp"])
    assert np.abs(tcp[:, -1] - tcp[:, 0]).max() > 0.01      # the expert moved: a real rollout
    assert np.abs(np.asarray(sh["wrench"])).max() > 1.0        # and pushed the box


def test_mass_scaling_recomputes_derived_constants_like_a_compiled_model():
    """A nominal box scaled x5 at runtime carries the constants MuJoCo compiles for a 5x box."""
    from cmpjax.sim.tasks.scene import DERIVED_FIELDS
    from cmpjax.sim.types import PhysicsParams

    task = get_task("boxflip")
    m, mh = task.model("nominal"), task.model("heavy")
    phys = PhysicsParams(qpos0=jax.numpy.asarray(m.qpos0[None]), qvel0=jax.numpy.zeros((1, m.nv)), model={})
    out = sweep.apply_cell(task, m, phys, {"object_mass_scale": 5})
    for k in DERIVED_FIELDS:
        np.testing.assert_allclose(np.asarray(out.model[k])[0], getattr(mh, k), rtol=1e-5, err_msg=k)
    jit = task.sample_physics(jax.random.PRNGKey(0), 4)           # +-10 % mass jitter per world
    box = m.body("box").id
    np.testing.assert_allclose(np.asarray(jit.model["body_subtreemass"])[:, box], np.asarray(jit.model["body_mass"])[:, box], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(jit.model["body_subtreemass"])[:, 0], np.asarray(jit.model["body_mass"]).sum(1), rtol=1e-6)
