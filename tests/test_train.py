"""Tests for cmpjax.learn.train (schedule, convergence, determinism, resume) and cmpjax.io.checkpoints."""
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import struct

from cmpjax.io import checkpoints
from cmpjax.learn import train as tr


def _linreg(n=256, seed=0):
    rng = np.random.default_rng(seed)
    w = rng.normal(size=(3, 2)).astype(np.float32)
    x = rng.normal(size=(n, 3)).astype(np.float32)
    y = x @ w + 0.01 * rng.normal(size=(n, 2)).astype(np.float32)
    return {"x": x, "y": y}, w


def _loss(params, batch, key):
    # a little key-dependent noise on the inputs so the loss key is part of determinism
    x = batch["x"] + 1e-3 * jax.random.normal(key, batch["x"].shape)
    err = x @ params["w"] + params["b"] - batch["y"]
    mse = jnp.mean(err**2)
    return mse, {"mse": mse}


P0 = {"w": jnp.zeros((3, 2)), "b": jnp.zeros(2)}
CFG = tr.TrainConfig(steps=100, batch_size=32, learning_rate=0.1, warmup_steps=5, log_every=20,
                     ckpt_every=40, keep=2, ema_decay=0.9, seed=3)


def test_lr_schedule_closed_form():
    cfg = tr.TrainConfig(steps=100, learning_rate=1e-3, warmup_steps=10, end_lr_ratio=0.1)
    s = tr.lr_schedule(cfg)
    for step in (0, 5, 10, 55, 100):
        if step <= 10:
            ref = 1e-3 * step / 10
        else:
            frac = (step - 10) / 90
            ref = 1e-4 + (1e-3 - 1e-4) * 0.5 * (1 + np.cos(np.pi * frac))
        np.testing.assert_allclose(float(s(step)), ref, rtol=1e-5, atol=1e-9)
    with pytest.raises(ValueError, match="warmup_steps"):
        tr.TrainConfig(steps=10, warmup_steps=10)
    with pytest.raises(ValueError, match="ema_decay"):
        tr.TrainConfig(ema_decay=1.0)


def test_batches_are_epoch_permutations():
    idx = np.stack([np.asarray(tr.batch_indices(0, s, 10, 3)) for s in range(6)])
    first, second = idx[:3].ravel(), idx[3:].ravel()  # 3 batches per epoch
    assert len(set(first)) == 9 and len(set(second)) == 9  # no repeats inside an epoch
    assert not np.array_equal(first, second)


def test_training_lowers_loss_and_validates():
    full, w = _linreg(320)
    data = {k: v[:256] for k, v in full.items()}
    val = {k: v[256:] for k, v in full.items()}
    lines = []
    state, hist = tr.train(_loss, P0, data, CFG, val_data=val, log=lines.append)
    assert int(state.step) == CFG.steps
    assert hist["train"][-1]["loss"] < 0.05 * hist["train"][0]["loss"]
    np.testing.assert_allclose(state.params["w"], w, atol=0.05)
    assert hist["val"][-1]["step"] == CFG.steps and hist["val"][-1]["mse"] < 0.01
    # the EMA trails the weights but ends close to them
    assert float(jnp.abs(state.ema_params["w"] - state.params["w"]).max()) < 0.1
    assert any("ETA" in l and "step 20/100" in l for l in lines)


def test_non_finite_steps_are_skipped_and_a_dead_run_raises():
    """A minibatch holding a NaN target skips its update (weights, EMA and optimiser as before it)
    while the other steps train as usual; data that are NaN everywhere raise a named error."""
    data, w = _linreg(256)
    bad = {"x": data["x"], "y": data["y"].copy()}
    bad["y"][7] = np.nan                                        # one example: one minibatch per epoch
    lines = []
    state, hist = tr.train(_loss, P0, bad, CFG, log=lines.append)
    skipped = sum(h["skipped"] * 20 for h in hist["train"])
    assert round(skipped) == CFG.steps // (256 // 32)           # one batch of each 8-batch epoch
    assert np.isfinite(np.asarray(state.params["w"])).all() and np.isfinite(np.asarray(state.ema_params["w"])).all()
    np.testing.assert_allclose(state.params["w"], w, atol=0.05)
    assert all(np.isfinite(h["loss"]) for h in hist["train"])
    assert any("non-finite steps skipped" in l for l in lines)
    step = tr.make_train_step(_loss, CFG, 256)
    s0 = tr.init_state(P0, CFG)
    for _ in range(8):                                          # find the poisoned batch of epoch 0
        s1, m = step(s0, jax.tree_util.tree_map(jnp.asarray, bad))
        if float(m["skipped"]):
            assert all(np.array_equal(a, b) for a, b in zip(jax.tree_util.tree_leaves((s0.params, s0.ema_params, s0.opt_state)),
                                                              jax.tree_util.tree_leaves((s1.params, s1.ema_params, s1.opt_state))))
            assert int(s1.step) == int(s0.step) + 1
            break
        s0 = s1
    else:
        raise AssertionError("no skipped step in the first epoch")
    dead = {"x": data["x"], "y": np.full_like(data["y"], np.nan)}
    with pytest.raises(FloatingPointError, match="every step from 1 to 20"):
        tr.train(_loss, P0, dead, CFG, log=None)


def test_deterministic_and_resumes_exactly(tmp_path):
    data, _ = _linreg()
    ref, _ = tr.train(_loss, P0, data, CFG, log=None)
    again, _ = tr.train(_loss, P0, data, CFG, log=None)
    np.testing.assert_array_equal(ref.params["w"], again.params["w"])
    other, _ = tr.train(_loss, P0, data, tr.TrainConfig(**{**CFG.__dict__, "seed": 4}), log=None)
    assert not np.array_equal(ref.params["w"], other.params["w"])

    ckpt = str(tmp_path / "ckpt")

    def crash(line):
        if line.startswith("step 60/"):
            raise KeyboardInterrupt  # interrupted after the step-40 checkpoint, before step 80's

    with pytest.raises(KeyboardInterrupt):
        tr.train(_loss, P0, data, CFG, ckpt_dir=ckpt, metadata={"norm": {"mean": [1.0, 2.0]}}, log=crash)
    assert checkpoints.Manager(ckpt).latest_step() == 40
    state, hist = tr.train(_loss, P0, data, CFG, ckpt_dir=ckpt, log=None)
    assert hist["resumed_from"] == 40 and int(state.step) == CFG.steps
    np.testing.assert_allclose(state.params["w"], ref.params["w"], rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(state.ema_params["b"], ref.ema_params["b"], rtol=1e-6, atol=1e-7)
    mgr = checkpoints.Manager(ckpt)
    assert mgr.all_steps() == [80, 100]  # keep=2
    restored, meta = mgr.restore(like=state)
    assert meta["norm"] == {"mean": [1.0, 2.0]} and meta["step"] == 100
    np.testing.assert_array_equal(restored.params["w"], state.params["w"])
    # a finished run does not train further when called again
    state2, hist2 = tr.train(_loss, P0, data, CFG, ckpt_dir=ckpt, log=None)
    assert hist2["resumed_from"] == 100
    np.testing.assert_array_equal(state2.params["w"], state.params["w"])


@struct.dataclass
class _Tree:
    a: jnp.ndarray
    nested: dict
    name: str = struct.field(pytree_node=False, default="x")


def test_checkpoint_round_trip(tmp_path):
    tree = _Tree(a=jnp.arange(4.0, dtype=jnp.float32),
                 nested={"i": jnp.array([[1, 2]], jnp.int32), "key": jax.random.key(7),
                         "raw": jax.random.PRNGKey(3)})
    path = str(tmp_path / "one")
    checkpoints.save(path, tree, {"mean": np.array([0.5, 1.5]), "n": 3})
    checkpoints.save(path, tree.replace(a=tree.a + 1), {"mean": np.array([0.5, 1.5]), "n": 4})  # overwrite
    out, meta = checkpoints.restore(path, like=tree)
    assert isinstance(out, _Tree) and meta == {"mean": [0.5, 1.5], "n": 4}
    np.testing.assert_array_equal(out.a, tree.a + 1)
    assert out.a.dtype == jnp.float32 and out.nested["i"].dtype == jnp.int32
    np.testing.assert_array_equal(jax.random.key_data(out.nested["key"]), jax.random.key_data(tree.nested["key"]))
    np.testing.assert_array_equal(jax.random.normal(out.nested["key"], (3,)), jax.random.normal(tree.nested["key"], (3,)))
    raw, _ = checkpoints.restore(path)  # no template: plain nested dicts
    np.testing.assert_array_equal(raw["nested"]["raw"], tree.nested["raw"])
    with pytest.raises(FileNotFoundError):
        checkpoints.restore(str(tmp_path / "missing"))
    mgr = checkpoints.Manager(str(tmp_path / "m"), keep=2)
    for s in (1, 2, 3):
        mgr.save(s, tree, {"s": s})
    assert mgr.all_steps() == [2, 3]
    # an unfinished (temporary) save is never taken as the latest step
    os.makedirs(tmp_path / "m" / "9.orbax-checkpoint-tmp-0")
    assert checkpoints.Manager(str(tmp_path / "m"), keep=2).latest_step() == 3
    with pytest.raises(FileNotFoundError):
        mgr.restore(step=1, like=tree)
    with pytest.raises(ValueError, match="keep"):
        checkpoints.Manager(str(tmp_path / "k"), keep=0)
