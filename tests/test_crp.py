"""Tests for the CRP blocks: cmpjax.learn.act and cmpjax.methods.crp (CRP Secs. A.2-A.5, C)."""
import dataclasses

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

from cmpjax.learn import act
from cmpjax.methods.crp import aggregation, current_model as cm, model as crp_model, preprocess as pp

TINY = dict(H=4, K=3, feat_dim=16, d_model=16, n_layers=1, n_heads=2, dropout=0.0, latent_dim=4,
            enc_layers=1, conv_channels=(16, 16, 16), mlp_ratio=2, current_hidden=16)
TCFG = crp_model.TrainConfig(learning_rate=3e-3, weight_decay=0.0, kl_max=0.0)   # shared: one compiled step


# ----------------------------------------------------------------------------------- preprocessing
def test_intent_velocity():
    q = np.cumsum(np.random.default_rng(0).normal(size=(7, 3)), axis=0)
    v = np.asarray(pp.intent_velocity(q))
    np.testing.assert_array_equal(v[0], 0.0)
    np.testing.assert_allclose(v[1:], q[1:] - q[:-1], rtol=1e-6)


def test_smooth_current_matches_scipy():
    rng = np.random.default_rng(1)
    I = rng.normal(size=(40, 3)).astype(np.float32)
    I[7, 1] = 50.0                                           # a PWM spike: removed by the median
    ref = ndimage.uniform_filter1d(ndimage.median_filter(I, size=(5, 1), mode="nearest"), 5, axis=0, mode="nearest")
    out = np.asarray(pp.smooth_current(I))
    np.testing.assert_allclose(out, ref, rtol=1e-5, atol=1e-5)
    assert np.abs(out[:, 1]).max() < 5.0
    with pytest.raises(ValueError, match="k_median"):
        pp.smooth_current(I, k_median=4)


def test_history_pads_first_frame_and_chunks():
    T, H, K = 12, 4, 3
    x = np.arange(T, dtype=np.float32)[:, None] * np.ones((1, 2))
    w = np.asarray(pp.history_windows(x, H))
    assert w.shape == (T, H, 2)
    np.testing.assert_array_equal(w[0, :, 0], [0, 0, 0, 0])
    np.testing.assert_array_equal(w[2, :, 0], [0, 0, 1, 2])
    np.testing.assert_array_equal(w[9, :, 0], [6, 7, 8, 9])
    c = np.asarray(pp.action_chunks(x, K))
    assert c.shape == (T - K + 1, K, 2)
    np.testing.assert_array_equal(c[4, :, 0], [4, 5, 6])
    with pytest.raises(ValueError, match="chunk"):
        pp.action_chunks(x[:2], K)


def test_small_motion_filter_and_samples():
    T, K = 30, 5
    q_cmd = np.zeros((T, 2), np.float32)
    q_cmd[10:20, 0] = np.linspace(0, 1, 10)                  # motion only in frames 10..19
    q_cmd[20:, 0] = 1.0
    s = pp.make_samples(q_cmd, q_cmd, np.zeros((T, 1)), H=3, K=K, eps_move=0.05)
    t = np.asarray(s["t"])
    # chunk t covers t..t+4: it moves > 0.05 iff it contains a step of the ramp beyond its own start
    disp = np.array([np.abs(q_cmd[i:i + K, 0] - q_cmd[i, 0]).max() for i in range(T - K + 1)])
    np.testing.assert_array_equal(t, np.nonzero(disp > 0.05)[0])
    assert 7 in t and 6 not in t and 19 not in t and 0 not in t
    np.testing.assert_allclose(s["actions"][0], q_cmd[t[0]:t[0] + K])
    np.testing.assert_allclose(s["obs"][0, -1], q_cmd[t[0]])
    full = pp.make_samples(q_cmd, q_cmd, np.zeros((T, 1)), H=3, K=K)
    assert full["obs"].shape == (T - K + 1, 3, 2) and full["current"].shape == (T - K + 1, 1)


def test_minmax_normalisation():
    rng = np.random.default_rng(2)
    x = rng.normal(size=(50, 4, 3)).astype(np.float32)
    x[..., 2] = 7.0                                          # constant feature -> unit range
    m = pp.fit_minmax(x)
    y = np.asarray(m.normalize(x))
    np.testing.assert_allclose(y[..., :2].min(axis=(0, 1)), -1.0, atol=1e-6)
    np.testing.assert_allclose(y[..., :2].max(axis=(0, 1)), 1.0, atol=1e-6)
    np.testing.assert_allclose(y[..., 2], -1.0)
    np.testing.assert_allclose(m.denormalize(y), x, rtol=1e-5, atol=1e-5)


# ------------------------------------------------------------------------------------ model, losses
def test_kl_and_annealing(x64):
    rng = np.random.default_rng(3)
    mu, logvar = rng.normal(size=5), rng.normal(size=5)
    var = np.exp(logvar)
    ref = np.sum(0.5 * (var + mu**2 - 1.0 - np.log(var)))    # closed-form Gaussian KL
    np.testing.assert_allclose(act.kl_divergence(mu, logvar), ref, rtol=1e-12)
    w = [float(act.kl_weight(e, 1e-5, 100)) for e in (0, 49, 99, 250)]
    np.testing.assert_allclose(w, [1e-7, 5e-6, 1e-5, 1e-5], rtol=1e-6)


def test_table2_defaults_and_shapes():
    cfg = act.ACTConfig(obs_dim=7, act_dim=5, current_dim=3)
    assert (cfg.H, cfg.K, cfg.feat_dim, cfg.d_model, cfg.n_layers, cfg.n_heads, cfg.dropout) == (10, 10, 64, 128, 4, 4, 0.1)
    params = jax.eval_shape(lambda k: act.init_params(cfg, k), jax.random.key(0))   # shapes only: cheap
    obs = jnp.zeros((2, 3, 10, 7))
    out = jax.eval_shape(lambda p, o, a: act.ACT(cfg).apply({"params": p}, o, a, train=True, rngs={
        "dropout": jax.random.key(1), "latent": jax.random.key(2)}), params, obs, jnp.zeros((2, 3, 10, 5)))
    assert out.actions.shape == (2, 3, 10, 5) and out.mu.shape == (2, 3, 32) and out.current.shape == (2, 3, 3)
    assert jax.eval_shape(lambda p, o: act.predict(p, cfg, o), params, obs[0, 0]).shape == (10, 5)
    n_dec = sum(k.startswith("dec_layers") for k in params)
    assert n_dec == 4
    with pytest.raises(ValueError, match="obs"):
        jax.eval_shape(lambda p, o: act.predict(p, cfg, o), params, jnp.zeros((9, 7)))
    with pytest.raises(ValueError, match="n_heads"):
        act.ACTConfig(obs_dim=1, act_dim=1, d_model=10, n_heads=4)


def test_style_latent_is_used_in_training_only():
    cfg = act.ACTConfig(obs_dim=3, act_dim=2, **TINY)
    params = jax.jit(lambda k: act.init_params(cfg, k))(jax.random.key(0))
    obs = jax.random.normal(jax.random.key(1), (4, 4, 3))
    a1 = jax.random.normal(jax.random.key(2), (4, 3, 2))
    f = jax.jit(lambda a: act.ACT(cfg).apply({"params": params}, obs, a, train=False))
    out1 = f(a1)
    assert not np.allclose(out1.actions, f(a1 + 1.0).actions)   # the posterior style shapes the chunk
    out0 = jax.jit(lambda o: act.ACT(cfg).apply({"params": params}, o, None))(obs)
    np.testing.assert_array_equal(out0.mu, 0.0)
    assert not np.allclose(out0.actions, out1.actions)


def test_overfits_tiny_dataset_without_kl():
    """lambda_KL = 0: a tiny dataset is fitted (near-)exactly, also through the current head."""
    rng = np.random.default_rng(4)
    cfg = act.ACTConfig(obs_dim=6, act_dim=2, current_dim=2, **TINY)
    batch = {"obs": jnp.asarray(rng.uniform(-1, 1, (8, 4, 6)), jnp.float32),
             "actions": jnp.asarray(rng.uniform(-1, 1, (8, 3, 2)), jnp.float32),
             "current": jnp.asarray(rng.uniform(-1, 1, (8, 2)), jnp.float32)}
    opt, train_step = crp_model.make_train_step(cfg, TCFG)
    params = act.init_params(cfg, jax.random.key(0))
    state = opt.init(params)
    key = jax.random.key(1)
    for _ in range(1500):
        key, k = jax.random.split(key)
        params, state, m = train_step(params, state, batch, k, 0)
    out = jax.jit(lambda p: act.ACT(cfg).apply({"params": p}, batch["obs"], batch["actions"], train=False))(params)
    assert float(m["kl_weight"]) == 0.0
    assert float(m["ref"]) < 5e-4
    np.testing.assert_allclose(out.actions, batch["actions"], atol=0.03)
    np.testing.assert_allclose(out.current, batch["current"], atol=0.03)


def test_train_loop_normalises_and_checkpoint_roundtrip(tmp_path):
    rng = np.random.default_rng(5)
    T = 30
    q_cmd = np.cumsum(rng.normal(0, 0.1, (T, 2)), axis=0).astype(np.float32)
    I = 10.0 + rng.normal(size=(T, 2)).astype(np.float32)
    obs = pp.teleop_observation(q_cmd, I, q_cmd)
    data = pp.make_samples(obs, q_cmd, I, H=4, K=3)
    cfg = act.ACTConfig(obs_dim=obs.shape[1], act_dim=2, current_dim=2, **TINY)
    model, hist = crp_model.train(cfg, dataclasses.replace(TCFG, epochs=3, batch_size=8), data, jax.random.key(0))
    assert len(hist) == 3 and all(np.isfinite(h["loss"]) for h in hist)
    np.testing.assert_allclose(model.obs_norm.lo, np.asarray(data["obs"]).reshape(-1, obs.shape[1]).min(0))
    crp_model.save(str(tmp_path / "ckpt"), model)
    back = crp_model.load(str(tmp_path / "ckpt"), cfg)
    w = data["obs"][:5]
    np.testing.assert_allclose(crp_model.predict_chunk(back, w), crp_model.predict_chunk(model, w), rtol=1e-6)
    agg = aggregation.make_params(M=3)
    st = crp_model.policy_init(model, agg)
    st, q = crp_model.policy_step(model, agg, st, w[0])
    np.testing.assert_allclose(q, crp_model.predict_chunk(model, w[0])[0], rtol=1e-6)


# -------------------------------------------------------------------------------------- aggregation
def test_aggregation_m1_returns_newest():
    p = aggregation.make_params(M=1, alpha=0.3)
    st = aggregation.init(p, 4, 2)
    rng = np.random.default_rng(6)
    for _ in range(5):
        c = rng.normal(size=(4, 2)).astype(np.float32)
        st, q = aggregation.step(p, st, c)
        np.testing.assert_allclose(q, c[0])


def test_aggregation_weights_follow_alpha_powers():
    alpha, M, K = 0.6, 3, 5
    np.testing.assert_allclose(aggregation.weights(M, alpha), np.array([1, 0.6, 0.36]) / 1.96, rtol=1e-6)
    rng = np.random.default_rng(7)
    chunks = rng.normal(size=(6, K, 2)).astype(np.float32)

    @chex.assert_max_traces(n=1)
    def run(p, cs):
        return jax.lax.scan(lambda s, c: aggregation.step(p, s, c), aggregation.init(p, K, 2), cs)[1]

    jrun = jax.jit(run)
    q = np.asarray(jrun(aggregation.make_params(M, alpha), chunks))
    q2 = np.asarray(jrun(aggregation.make_params(M, 0.9), chunks))   # alpha is a leaf: no retrace
    assert not np.allclose(q, q2)
    for t in range(6):                                       # direct eq. 18 with the candidates that exist
        ms = [m for m in range(M) if t - m >= 0]
        w = np.array([alpha**m for m in ms])
        ref = sum(wi * chunks[t - m, m] for wi, m in zip(w, ms)) / w.sum()
        np.testing.assert_allclose(q[t], ref, rtol=1e-5, atol=1e-6)


def test_aggregation_skips_candidates_older_than_chunk():
    p = aggregation.make_params(M=4, alpha=1.0)
    st = aggregation.init(p, 2, 1)
    for v in (1.0, 2.0, 3.0):
        st, q = aggregation.step(p, st, jnp.full((2, 1), v))
    np.testing.assert_allclose(q, [2.5])                     # only chunks from now and 1 step ago reach "now"


# ------------------------------------------------------------------------------------ current model
def test_current_model_roundtrip_and_friction(x64):
    p = cm.CurrentModelParams(k_tau=jnp.array([0.05, 0.08]), I0=jnp.array([0.1, -0.2]), eta=0.8, r=jnp.array([100.0, 50.0]),
                              b=0.02, c=0.1, c_s=0.15, v_s=0.05, k_cable=0.3, q_cable=0.1, noise_std=0.0)
    rng = np.random.default_rng(8)
    q, qd, tau = rng.normal(size=(3, 10, 2))
    I = cm.measured_current(p, tau, q, qd, tau_dyn=0.01, tau_gravity=0.2)
    np.testing.assert_allclose(cm.joint_torque(p, I, q, qd, tau_dyn=0.01, tau_gravity=0.2), tau, rtol=1e-10, atol=1e-12)
    qd1 = np.array([1e-3, 1.0, -1.0])
    f = np.asarray(cm.friction(cm.CurrentModelParams(b=0.02, c=0.1, c_s=0.15, v_s=0.05), qd1))
    ref = 0.02 * qd1 + 0.1 * np.sign(qd1) + 0.05 * np.exp(-(qd1 / 0.05) ** 2) * np.sign(qd1)
    np.testing.assert_allclose(f, ref, rtol=1e-12)
    assert abs(f[0] - 0.15) < 1e-3                           # static friction c_s near zero velocity
    tau_em = cm.joint_torque(cm.CurrentModelParams(k_tau=0.1, I0=0.5, eta=0.9, r=10.0), 2.5, 0.0, 0.0)
    np.testing.assert_allclose(tau_em, 0.9 * 10 * 0.1 * 2.0)  # eq. 19-20 without losses


def test_current_model_noise_statistics():
    p = cm.CurrentModelParams(k_tau=0.1, eta=1.0, r=1.0, noise_std=0.05)
    I = cm.measured_current(p, jnp.zeros(20000), 0.0, 0.0, key=jax.random.key(0))
    np.testing.assert_allclose(np.std(np.asarray(I)) * 0.1, 0.05, rtol=0.05)
    assert abs(float(jnp.mean(I))) < 0.01
