"""Tests for the GIPD policy wiring, datasets and their training (cmpjax.methods.gipd.policy/data)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cmpjax.geometry import quaternion as quat
from cmpjax.io import checkpoints
from cmpjax.learn import train as tr
from cmpjax.methods.gipd import data as gdata
from cmpjax.methods.gipd import labels
from cmpjax.methods.gipd import policy as gp
from cmpjax.primitives import gip, prodmp

DT, H, T_EP, H_O = 0.1, 8, 24, 2
K_REF = 1000.0   # N/m: the stiffness channel's unit (targets are K / K_REF, as in the experiment)
GCFG = gip.GIPConfig(prodmp.ProDMPConfig(n_basis=6, tau=(H - 1) * DT))
_targets = jax.jit(lambda p, q, K, n: labels.horizon_targets(p, q, K, n, DT, H, stride=2, config=GCFG))


def _episode(c):
    """Toy GIP demonstration with context c: straight-line motion, yaw rotation, stiffness and
    direction varying smoothly with time; obs = [c, p]."""
    t = np.arange(T_EP) * DT
    v = 0.1 * np.array([c, -c, 0.5])
    p = np.array([0.4, 0.0, 0.3]) + t[:, None] * v
    q = np.asarray(quat.exp(np.stack([0 * t, 0 * t, 0.4 * c * t], -1)))
    k_par = 1000.0 - 500.0 * t / t[-1]
    n = np.stack([0.3 * np.sin(t), 0 * t, np.ones_like(t)], -1)
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    K = (1000.0 * np.eye(3) + (k_par - 1000.0)[:, None, None] * n[:, :, None] * n[:, None, :]) / K_REF
    obs = np.concatenate([np.full((T_EP, 1), c), p], -1).astype(np.float32)
    tg = _targets(*(jnp.asarray(x, jnp.float32) for x in (p, q, K, n)))
    return obs, tg


@pytest.fixture(scope="module")
def dataset():
    eps = [_episode(c) for c in np.linspace(-1.0, 1.0, 6)]
    return gdata.make_dataset([e[0] for e in eps], [e[1] for e in eps], H_O)


def test_dataset_windows_split_and_stats(dataset):
    ds = dataset
    m_per = (T_EP - H) // 2 + 1
    assert ds.size == 6 * m_per and ds.obs.shape == (6 * m_per, H_O, 4) and ds.X0.shape == (6 * m_per, H, 15)
    # history of the horizon starting at frame s is frames s-1, s (clamped at the episode start)
    e1 = np.asarray(ds.obs[m_per:2 * m_per])
    starts = np.asarray(ds.start[m_per:2 * m_per])
    obs1 = _episode(np.linspace(-1, 1, 6)[1])[0]
    np.testing.assert_allclose(e1[:, 1], obs1[starts])
    np.testing.assert_allclose(e1[:, 0], obs1[np.maximum(starts - 1, 0)])
    # position goal relative to the boundary: the decoder is translation-covariant
    th = ds.theta[:3]
    rel = gip.decode_coords(gip.GIPParams.unstack(th), gp._relative_boundary(gdata.take(ds.boundary, [0, 1, 2])),
                            jnp.arange(H) * DT, GCFG)
    np.testing.assert_allclose(rel + gdata.position_offset(gdata.take(ds.boundary, [0, 1, 2])), ds.X0[:3],
                               atol=1e-4)
    train, val = gdata.split(ds, 0.34, seed=0)
    tr_ep, va_ep = set(np.asarray(train.episode)), set(np.asarray(val.episode))
    assert not tr_ep & va_ep and len(tr_ep | va_ep) == 6 and len(va_ep) == 2
    st = gdata.compute_stats(train)
    np.testing.assert_allclose(st.obs.mean, np.asarray(train.obs).reshape(-1, 4).mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(st.obs.std, np.asarray(train.obs).reshape(-1, 4).std(0), rtol=1e-4)
    assert st.theta.mean.shape == (15, 7) and float(st.X.std.min()) >= 1e-3
    back = gdata.stats_from_json(gdata.stats_to_json(st))
    np.testing.assert_array_equal(back.theta.std, st.theta.std)
    with pytest.raises(ValueError, match="targets"):
        gdata.make_dataset([np.zeros((5, 4))], [], H_O)


CFG = gp.PolicyConfig(obs_dim=4, h_o=H_O, horizon=H, dt=DT, gip=GCFG,
                      diffusion_steps=20, sample_steps=4, down_dims=(16,), step_embed_dim=16,
                      obs_embed_dim=32, head_hidden=(64,), kernel_size=3, k_ref=K_REF)
NS = 12  # worlds per sampling call (one compiled sampler shared by the tests)


def _on_manifolds(traj, b):
    np.testing.assert_allclose(jnp.linalg.norm(traj.q, axis=-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(jnp.linalg.norm(traj.n, axis=-1), 1.0, atol=1e-5)
    np.testing.assert_allclose(traj.K, jnp.swapaxes(traj.K, -1, -2), rtol=1e-5, atol=1e-3)
    assert float(jnp.linalg.eigvalsh(traj.K).min()) > 0.0
    # the decoded sample starts exactly at the boundary state
    np.testing.assert_allclose(traj.p[..., 0, :], b.p, atol=1e-5)
    np.testing.assert_allclose(quat.distance(traj.q[..., 0, :], b.q), 0.0, atol=2e-3)
    np.testing.assert_allclose(traj.K[..., 0, :, :], b.K, rtol=1e-4, atol=1e-2)


@pytest.fixture(scope="module")
def trained(dataset, tmp_path_factory):
    train, val = gdata.split(dataset, 0.34, seed=0)
    stats = gdata.compute_stats(train)
    pol = gp.init_policy(jax.random.PRNGKey(0), CFG, stats)
    cfg = tr.TrainConfig(steps=300, batch_size=32, learning_rate=3e-3, warmup_steps=20, log_every=50,
                         ckpt_every=150, ema_decay=0.95, seed=0)
    ckpt = str(tmp_path_factory.mktemp("gipd") / "ckpt")
    state, hist = tr.train(gp.make_loss(CFG, stats), pol.variables, train, cfg, val_data=val, ckpt_dir=ckpt,
                           metadata={"stats": gdata.stats_to_json(stats)}, log=None)
    return pol.replace(variables=state.ema_params), pol, hist, train, ckpt


def test_training_lowers_loss_and_samples_lie_on_manifolds(trained, dataset):
    pol, untrained, hist, train, _ = trained
    assert hist["train"][-1]["loss"] < 0.5 * hist["train"][0]["loss"]
    assert hist["train"][-1]["L_p"] < 0.3 * hist["train"][0]["L_p"]
    idx = np.linspace(0, train.size - 1, NS).astype(int)
    b = gdata.take(train.boundary, idx)
    obs = train.obs[idx]
    target = gip.unvectorize(train.X0[idx], b)
    errs = {}
    for name, p in (("trained", pol), ("untrained", untrained)):
        traj = gp.jit_sample(p, obs, b, jax.random.PRNGKey(1))
        assert traj.p.shape == (len(idx), H, 3) and traj.K.shape == (len(idx), H, 3, 3)
        _on_manifolds(traj, b)
        errs[name] = float(jnp.mean(jnp.linalg.norm(traj.p[:, -1] - target.p[:, -1], axis=-1)))
    assert errs["trained"] < 0.5 * errs["untrained"], errs


def test_sample_batches_over_worlds(trained):
    pol, _, _, train, _ = trained
    b = gdata.take(train.boundary, np.arange(NS))
    obs = train.obs[:NS]
    flat = gp.jit_sample(pol, obs, b, jax.random.PRNGKey(3))
    # vmapped single-world calls: same shapes, on the manifolds, independent of the batch layout
    one = jax.jit(jax.vmap(lambda o, bb, k: gp.sample(pol, o, bb, k)))(obs, b, jax.random.split(jax.random.PRNGKey(3), NS))
    assert one.p.shape == flat.p.shape == (NS, H, 3)
    _on_manifolds(one, b)
    # world i's chunk depends on world i's inputs only
    obs2 = obs.at[0].add(0.5)
    flat2 = gp.jit_sample(pol, obs2, b, jax.random.PRNGKey(3))
    np.testing.assert_allclose(flat2.p[1:], flat.p[1:], rtol=1e-5, atol=1e-6)
    assert float(jnp.abs(flat2.p[0] - flat.p[0]).max()) > 1e-6
    with pytest.raises(ValueError, match="obs must have shape"):
        gp.sample(pol, obs[:, :1], b, jax.random.PRNGKey(0))


def test_checkpoint_round_trip_and_resume(trained, tmp_path):
    """Saved policies sample identically; the training checkpoint sits at the last step (exact
    resumption of :func:`cmpjax.learn.train.train` is tested in tests/test_train.py)."""
    pol, _, hist, train, ckpt = trained
    path = str(tmp_path / "policy")
    gp.save_policy(path, pol, {"note": "toy"})
    back, meta = gp.load_policy(path)
    assert back.config == pol.config and meta["note"] == "toy"
    b = gdata.take(train.boundary, np.arange(NS))
    a1 = gp.jit_sample(pol, train.obs[:NS], b, jax.random.PRNGKey(7))
    a2 = gp.jit_sample(back, train.obs[:NS], b, jax.random.PRNGKey(7))
    for x, y in zip(jax.tree_util.tree_leaves(a1), jax.tree_util.tree_leaves(a2)):
        np.testing.assert_array_equal(x, y)
    restored, meta = checkpoints.Manager(ckpt).restore()
    assert meta["step"] == 300 and int(restored["step"]) == 300 and "stats" in meta
    np.testing.assert_allclose(gdata.stats_from_json(meta["stats"]).X.std, pol.stats.X.std)


def test_cond_rates_off_the_network_ignores_the_boundary_rates(dataset, tmp_path):
    """With ``cond_rates=False`` the denoiser's output is blind to the boundary's rates (only the
    decoder meets them); with the default it is not. The flag survives a save/load, and a config
    saved before the flag existed loads with the default."""
    stats = gdata.compute_stats(dataset)
    b = gdata.take(dataset.boundary, np.arange(NS))
    b_fast = b.replace(pdot=b.pdot + 0.05)
    obs = dataset.obs[:NS]
    z = jax.random.normal(jax.random.PRNGKey(2), (NS, H, gip.DIM))
    k = jnp.full((NS,), 5, jnp.int32)
    outs = {}
    for flag in (True, False):
        cfg = gp.PolicyConfig(**{**CFG.__dict__, "cond_rates": flag})
        pol = gp.init_policy(jax.random.PRNGKey(0), cfg, stats)
        assert gp._cond(cfg, stats, obs, b).shape == (NS, gp.cond_dim(cfg))
        net = gp.make_network(cfg)
        outs[flag] = [net.apply(pol.variables, z, k, gp._cond(cfg, stats, obs, bb)) for bb in (b, b_fast)]
    assert float(jnp.abs(outs[True][0] - outs[True][1]).max()) > 1e-4
    np.testing.assert_array_equal(outs[False][0], outs[False][1])
    cfg = gp.PolicyConfig(**{**CFG.__dict__, "cond_rates": False})
    gp.save_policy(str(tmp_path / "p"), gp.init_policy(jax.random.PRNGKey(0), cfg, stats))
    assert gp.load_policy(str(tmp_path / "p"))[0].config.cond_rates is False
    old = {k: v for k, v in CFG.to_json().items() if k != "cond_rates"}
    assert gp.PolicyConfig.from_json(old).cond_rates is True


@pytest.mark.slow
def test_dp_variant_shapes_and_training(dataset):
    cfg = gp.PolicyConfig(**{**CFG.__dict__, "head": "trajectory"})
    stats = gdata.compute_stats(dataset)
    pol = gp.init_policy(jax.random.PRNGKey(0), cfg, stats)
    state, hist = tr.train(gp.make_loss(cfg, stats), pol.variables, dataset,
                           tr.TrainConfig(steps=120, batch_size=32, learning_rate=3e-3, warmup_steps=10,
                                          log_every=40, ckpt_every=0), log=None)
    assert hist["train"][-1]["loss"] < 0.5 * hist["train"][0]["loss"]
    b = gdata.take(dataset.boundary, np.arange(NS))
    traj = gp.jit_sample(pol.replace(variables=state.ema_params), dataset.obs[:NS], b, jax.random.PRNGKey(0))
    assert traj.p.shape == (NS, H, 3)
    np.testing.assert_allclose(traj.K, jnp.broadcast_to(b.K[:, None], traj.K.shape), rtol=1e-4, atol=1e-2)
    np.testing.assert_allclose(jnp.linalg.norm(traj.q, axis=-1), 1.0, atol=1e-5)
    with pytest.raises(ValueError, match="head"):
        gp.PolicyConfig(obs_dim=4, head="mlp")


def test_next_boundary_pose_rates_always_stiffness_and_direction_rates_on_request():
    from cmpjax.methods.gipd import execution as ex
    from scipy.spatial.transform import Rotation
    dt, v, w = 0.002, np.array([0.03, -0.01, 0.02]), 0.7          # m/s, rad/s about z
    t = np.array([0.1 - dt, 0.1])
    p = np.array([0.4, 0.0, 0.05]) + t[:, None] * v
    q = Rotation.from_rotvec(np.outer(w * t, [0, 0, 1])).as_quat()[:, [3, 0, 1, 2]]
    K = np.stack([np.diag([900.0, 1000, 1100]), np.diag([800.0, 1000, 1200])]) / 1000.0
    n = np.array([[1.0, 0, 0], [np.cos(0.01), np.sin(0.01), 0]])
    b = ex._next_boundary(*(jnp.asarray(x, jnp.float32) for x in (p, q, K, n)), dt)
    np.testing.assert_allclose(b.p, p[-1], atol=1e-6)
    np.testing.assert_allclose(b.pdot, v, atol=2e-4)
    np.testing.assert_allclose(b.omega, [0, 0, w], atol=2e-3)
    np.testing.assert_allclose(b.K, K[-1], atol=1e-6)
    np.testing.assert_allclose(b.n, n[-1], atol=1e-6)
    assert float(jnp.abs(b.Kdot).max()) == 0.0 and float(jnp.abs(b.ndot).max()) == 0.0   # default "pose"
    a = ex._next_boundary(*(jnp.asarray(x, jnp.float32) for x in (p, q, K, n)), dt, "all")
    np.testing.assert_allclose(a.pdot, b.pdot)
    np.testing.assert_allclose(a.omega, b.omega)
    np.testing.assert_allclose(a.Kdot, (K[1] - K[0]) / dt, rtol=1e-3, atol=1e-3)
    np.testing.assert_allclose(a.ndot, (n[1] - n[0]) / dt, rtol=1e-3, atol=2e-3)
    with pytest.raises(ValueError, match="chain_rates must be one of"):
        gp.PolicyConfig(obs_dim=4, chain_rates="none")


def test_gipd_policy_anchor_and_stiffness_clip(trained):
    """execution.gipd_policy on a stub task: the plan starts at the previous plan's end
    ("reference") or at the measured TCP ("measured"); k_bounds clips the commanded stiffness's
    eigenvalues into the range and keeps its eigenvectors."""
    from types import SimpleNamespace
    from cmpjax.methods.gipd import execution as ex
    pol = trained[0]

    class Task:                      # hashable stub: the policy reads only task.observe
        observe = staticmethod(lambda obs: obs.o)

    task = Task()
    ticks, dt = 10, 0.01
    ps = ex.init_boundary_state(H_O, 4, jnp.eye(3), jnp.array([0.0, 0.0, 1.0]), ticks)
    ps = ps.replace(frame=jnp.asarray(3, jnp.int32),
                    b=ps.b.replace(p=jnp.array([0.4, 0.0, 0.3]), K=jnp.diag(jnp.array([0.5, 1.0, 1.5]))))
    tcp = jnp.array([0.4, 0.0, 0.35])
    obs = SimpleNamespace(o=jnp.array([0.5, 0.4, 0.0, 0.35]),
                          robot=SimpleNamespace(tcp_pos=tcp, tcp_quat=jnp.array([1.0, 0.0, 0.0, 0.0])))
    plans = {}
    for anchor, k_bounds in (("reference", None), ("measured", None), ("measured", (800.0, 900.0))):
        fn = ex.gipd_policy(task, pol, None, None, ticks, dt, k_bounds=k_bounds, anchor=anchor)
        plans[anchor, k_bounds] = fn(ps, obs, jax.random.PRNGKey(0))[1]
    np.testing.assert_allclose(plans["reference", None].p[0], ps.b.p, atol=1e-4)
    np.testing.assert_allclose(plans["measured", None].p[0], tcp, atol=1e-4)
    # the same sample with and without the clip
    raw, clipped = plans["measured", None].K, plans["measured", (800.0, 900.0)].K
    lam = np.linalg.eigvalsh(np.asarray(clipped))
    assert lam.min() >= 800.0 - 1e-2 and lam.max() <= 900.0 + 1e-2
    assert np.linalg.eigvalsh(np.asarray(raw)).max() - np.linalg.eigvalsh(np.asarray(raw)).min() > 100.0
    np.testing.assert_allclose(raw @ clipped, clipped @ raw, atol=1e-3 * 1e6)   # same eigenvectors
    with pytest.raises(ValueError, match="anchor must be one of"):
        ex.gipd_policy(task, pol, None, None, ticks, dt, anchor="tcp")
    with pytest.raises(ValueError, match="k_bounds"):
        ex.gipd_policy(task, pol, None, None, ticks, dt, k_bounds=(900.0, 800.0))
