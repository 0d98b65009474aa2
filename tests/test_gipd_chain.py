"""The GIPD plan chain's feedback, its balanced loss and the executed steps per plan (issue 29).

Independent truths: scipy's rotations and matrix logarithm, sample statistics of the boundary
perturbation, the exact boundary constraint of the ProDMP decoder, gradient shares measured with
``jax.grad`` and the eq. 12 identity of an epsilon prediction.
"""
import dataclasses
from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from scipy.spatial.transform import Rotation

from cmpjax.geometry import quaternion as quat
from cmpjax.geometry import spd
from cmpjax.methods.gipd import data as gdata
from cmpjax.methods.gipd import execution as ex
from cmpjax.methods.gipd import labels
from cmpjax.methods.gipd import loss as gloss
from cmpjax.methods.gipd import policy as gp
from cmpjax.primitives import gip, prodmp

DT, H, T_EP, H_O = 0.1, 8, 20, 2
GCFG = gip.GIPConfig(prodmp.ProDMPConfig(n_basis=4, tau=(H - 1) * DT))
CFG = gp.PolicyConfig(obs_dim=4, h_o=H_O, horizon=H, dt=DT, gip=GCFG, diffusion_steps=10, sample_steps=2,
                      down_dims=(8,), step_embed_dim=8, obs_embed_dim=8, head_hidden=(16,), kernel_size=3,
                      n_groups=4, k_ref=1000.0)


def _episode(c):
    """A BoxFlip-like demonstration: centimetre motion, stiffness 1500 -> 300 N/m along a turning n."""
    t = np.arange(T_EP) * DT
    p = np.array([0.4, 0.0, 0.1]) + 0.02 * np.stack([np.sin(t + c), c * t, -t], -1)
    q = np.asarray(quat.exp(np.stack([0 * t, 0.2 * c * t, 0 * t], -1)))
    n = np.stack([np.sin(0.5 * t), 0 * t, np.cos(0.5 * t)], -1)
    k_par = 1500.0 - 1200.0 * np.clip(t / t[-1] * 2 - 0.5, 0, 1)
    K = (1500.0 * np.eye(3) + (k_par - 1500.0)[:, None, None] * n[:, :, None] * n[:, None, :]) / 1000.0
    tg = labels.horizon_targets(*(jnp.asarray(x, jnp.float32) for x in (p, q, K, n)), DT, H, stride=2, config=GCFG)
    obs = np.concatenate([np.full((T_EP, 1), c), p], -1).astype(np.float32)
    return obs, tg


@pytest.fixture(scope="module")
def dataset():
    eps = [_episode(c) for c in np.linspace(-1.0, 1.0, 4)]
    return gdata.make_dataset([e[0] for e in eps], [e[1] for e in eps], H_O)


def test_boundary_features_against_scipy():
    rng = np.random.default_rng(0)
    q_tcp = Rotation.random(random_state=1)
    rel = Rotation.from_rotvec([0.03, -0.02, 0.05])
    q_b = rel * q_tcp
    A = rng.normal(size=(3, 3))
    K = A @ A.T + 0.5 * np.eye(3)
    n = np.array([0.0, 0.6, 0.8])
    wxyz = lambda r: r.as_quat()[[3, 0, 1, 2]]
    b = gip.boundary(jnp.array([0.41, 0.02, 0.10]), wxyz(q_b), K, n)
    f = np.asarray(gp.boundary_features(b, jnp.array([0.40, 0.0, 0.11]), jnp.asarray(wxyz(q_tcp), jnp.float32)))
    np.testing.assert_allclose(f[:3], np.array([0.01, 0.02, -0.01]) / gp.P_SCALE, atol=1e-4)
    np.testing.assert_allclose(f[3:6], rel.as_rotvec() / gp.R_SCALE, atol=1e-3)
    L = scipy.linalg.logm(K).real
    mandel = np.array([L[0, 0], L[1, 1], L[2, 2], *(np.sqrt(2) * L[[1, 0, 0], [2, 2, 1]])])
    np.testing.assert_allclose(np.sort(f[6:9]), np.sort(mandel[:3]), atol=1e-4)   # diagonal, any Mandel order
    np.testing.assert_allclose(np.sum(f[6:12] ** 2), np.sum(L ** 2), rtol=1e-4)    # Mandel is an isometry
    np.testing.assert_allclose(f[12:], n, atol=1e-6)


def test_perturb_boundary_statistics():
    M = 4000
    K0 = jnp.broadcast_to(jnp.diag(jnp.array([1.5, 1.0, 0.2])), (M, 3, 3))
    n0 = jnp.broadcast_to(jnp.array([0.0, 0.0, 1.0]), (M, 3))
    b = gip.boundary(jnp.zeros((M, 3)), jnp.broadcast_to(jnp.array([1.0, 0, 0, 0]), (M, 4)), K0, n0)
    noise = (0.005, 0.05, 0.5, 0.3)
    pb = gp.perturb_boundary(jax.random.PRNGKey(0), b, noise, 1.0)
    np.testing.assert_allclose(np.std(np.asarray(pb.p), 0), 0.005, rtol=0.05)
    ang = np.asarray(quat.distance(pb.q, b.q))      # |rotation vector| of 3 N(0, s^2): mean s sqrt(8/pi)
    np.testing.assert_allclose(ang.mean(), 0.05 * np.sqrt(8 / np.pi), rtol=0.05)
    assert bool(jnp.all(spd.is_spd(pb.K)))
    # affine-invariant distance^2 = |S|_F^2, S symmetric with 9 entries of variance s_K^2
    np.testing.assert_allclose(np.mean(np.asarray(spd.airm_distance_sq(pb.K, b.K))), 9 * 0.5 ** 2, rtol=0.06)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(pb.n), axis=-1), 1.0, atol=1e-5)
    theta = np.arccos(np.clip(np.asarray(pb.n)[:, 2], -1, 1))    # tangent angle of 2 N(0, s^2): Rayleigh
    np.testing.assert_allclose(theta.mean(), 0.3 * np.sqrt(np.pi / 2), rtol=0.05)
    same = gp.perturb_boundary(jax.random.PRNGKey(0), b, noise, 0.0)
    for x, y in zip(jax.tree_util.tree_leaves(same), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)
    half = gp.perturb_boundary(jax.random.PRNGKey(1), b, noise, 0.5)
    moved = np.any(np.asarray(half.p) != 0.0, axis=-1)
    assert 0.45 < moved.mean() < 0.55


def test_training_targets_start_at_the_perturbed_boundary_and_return_to_the_labels(dataset):
    cfg = dataclasses.replace(CFG, boundary_noise=(0.01, 0.05, 0.5, 0.3), boundary_noise_prob=1.0)
    b, X0 = gp.training_targets(cfg, dataset, jax.random.PRNGKey(0))
    traj = gip.unvectorize(X0, b)
    label = gip.unvectorize(dataset.X0, dataset.boundary)
    np.testing.assert_allclose(traj.p[:, 0], b.p, atol=1e-5)
    np.testing.assert_allclose(traj.K[:, 0], b.K, rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(np.sum(np.asarray(traj.n[:, 0] * b.n), -1), 1.0, atol=1e-5)
    assert not np.allclose(np.asarray(b.p), np.asarray(dataset.boundary.p), atol=1e-3)
    # at the horizon's end the refitted target is back near the label: much closer than at its start
    d0 = np.linalg.norm(np.asarray(traj.p[:, 0] - label.p[:, 0]), axis=-1)
    d1 = np.linalg.norm(np.asarray(traj.p[:, -1] - label.p[:, -1]), axis=-1)
    assert np.median(d1) < 0.25 * np.median(d0)
    k0 = np.asarray(spd.airm_distance(traj.K[:, 0], label.K[:, 0]))
    k1 = np.asarray(spd.airm_distance(traj.K[:, -1], label.K[:, -1]))
    assert np.median(k1) < 0.25 * np.median(k0)
    assert float(jnp.abs(b.Kdot).max()) == 0.0 and float(jnp.abs(b.ndot).max()) == 0.0   # chain_rates="pose"


def test_the_network_sees_the_boundary_stiffness_only_with_cond_boundary(dataset):
    stats = gdata.compute_stats(dataset)
    b = gdata.take(dataset.boundary, np.arange(4))
    b_soft = b.replace(K=0.3 * b.K)
    obs, z, k = dataset.obs[:4], jax.random.normal(jax.random.PRNGKey(1), (4, H, gip.DIM)), jnp.full((4,), 3)
    for flag in (True, False):
        cfg = dataclasses.replace(CFG, cond_boundary=flag)
        pol = gp.init_policy(jax.random.PRNGKey(0), cfg, stats)
        out = [gp.make_network(cfg).apply(pol.variables, z, k, gp._cond(cfg, stats, obs, bb)) for bb in (b, b_soft)]
        assert (float(jnp.abs(out[0] - out[1]).max()) > 1e-4) == flag


def test_balanced_weights_give_every_term_a_share_of_the_gradient(dataset):
    """With unit weights the position term (m^2, centimetre motions) has almost no gradient; with
    the balanced rule every term has at least 5% of the summed per-term gradient norms."""
    cfg = dataclasses.replace(CFG, boundary_noise_prob=0.0)
    stats = gdata.compute_stats(dataset)
    b = dataset.boundary
    w = gloss.balanced_weights(gip.unvectorize(dataset.X0, b), b.p, b.q, b.K, b.n, dataset.nu, dataset.gamma)
    # the rule: a prediction holding the boundary scores 1 in every weighted term
    hold = gloss.hold_prediction(gip.unvectorize(dataset.X0, b), b.p, b.q, b.K, b.n)
    t = gloss.geometric_terms(hold, gip.unvectorize(dataset.X0, b), dataset.nu, dataset.gamma)
    for name in ("L_p", "L_R", "L_K", "L_n"):
        np.testing.assert_allclose(getattr(w, "lambda_" + name[2:]) * jnp.mean(t[name]), 1.0, rtol=1e-4)
    v = gp.init_policy(jax.random.PRNGKey(0), cfg, stats).variables
    shares = lambda wts: gp.gradient_shares(v, cfg, stats, dataset, wts, jax.random.PRNGKey(3), max_level=3)
    unit, bal = shares(gloss.LossWeights()), shares(w)
    assert unit["L_p"] < 0.02, unit
    assert min(bal.values()) > 0.05, bal


def test_epsilon_prediction_satisfies_eq_12(dataset):
    """DP head with ``prediction="epsilon"``: the clean estimate and the network's noise put back
    together by eq. 12 give the noisy input (where the estimate is not clipped)."""
    cfg = dataclasses.replace(CFG, head="trajectory", prediction="epsilon")
    stats = gdata.compute_stats(dataset)
    pol = gp.init_policy(jax.random.PRNGKey(0), cfg, stats)
    b = gdata.take(dataset.boundary, np.arange(4))
    cond = gp._cond(cfg, stats, dataset.obs[:4], b)
    z = jax.random.normal(jax.random.PRNGKey(1), (4, H, gp.DP_DIM))
    k = jnp.array([0, 3, 6, 9])
    x0 = gp.x0_estimate(pol.variables, cfg, stats, z, k, cond, b)
    eps = gp.make_network(cfg).apply(pol.variables, z, k, cond)
    ab = gp.make_schedule(cfg).alpha_bars[k][:, None, None]
    free = np.abs(np.asarray(x0)) < gp.X0_CLIP
    back = jnp.sqrt(ab) * x0 + jnp.sqrt(1 - ab) * eps
    np.testing.assert_allclose(np.asarray(back)[free], np.asarray(z)[free], atol=1e-4)
    assert free.mean() > 0.5
    with pytest.raises(ValueError, match="prediction"):
        dataclasses.replace(CFG, prediction="epsilon")


class _Task:                      # hashable stub: the policies read only task.observe
    observe = staticmethod(lambda obs: obs.o)


def _obs(x):
    tcp = jnp.array([0.4, 0.0, 0.1 + x])
    return SimpleNamespace(o=jnp.array([0.0, 0.4, 0.0, 0.1 + x]),
                           robot=SimpleNamespace(tcp_pos=tcp, tcp_quat=jnp.array([1.0, 0.0, 0.0, 0.0])))


@pytest.mark.parametrize("head", ["gip", "trajectory"])
def test_a_plan_runs_for_execute_steps_then_the_next_starts_at_its_end(dataset, head):
    cfg = dataclasses.replace(CFG, head=head)
    pol = gp.init_policy(jax.random.PRNGKey(0), cfg, gdata.compute_stats(dataset))
    ticks, dt, E = 5, 0.02, 3
    if head == "gip":
        fn = ex.gipd_policy(_Task(), pol, None, None, ticks, dt, execute=E)
    else:
        fn = ex.dp_policy(_Task(), pol, ticks, dt, 1000.0, execute=E)
    ps = ex.init_boundary_state(H_O, 4, jnp.eye(3), jnp.array([0.0, 0.0, 1.0]), E * ticks)
    segs, states = [], []
    for i in range(E + 1):
        ps, plan = fn(ps, _obs(0.001 * i), jax.random.PRNGKey(10 + i))
        segs.append(plan)
        states.append(ps)
    for s in states[1:E]:                 # the plan is kept for E steps, whatever the new observation
        np.testing.assert_array_equal(s.p, states[0].p)
    joined = np.concatenate([np.asarray(s.p) for s in segs[:E]])
    np.testing.assert_array_equal(joined, np.asarray(states[0].p))
    assert not np.array_equal(np.asarray(states[E].p), np.asarray(states[0].p))
    if head == "gip":   # the decoder meets the boundary: the next plan starts at the last one's end
        np.testing.assert_allclose(segs[E].p[0], states[0].b.p, atol=1e-5)
    assert int(states[E].frame) == E + 1
    with pytest.raises(ValueError, match="execute must be in"):
        ex.gipd_policy(_Task(), pol, None, None, ticks, dt, execute=H)


def test_executed_targets_keep_the_commanded_component_along_n():
    """The executed offset (2, 1, -3) mm against n = z: x, y follow the execution, z the command;
    against n = (1, 0, 0): only x is commanded. Demonstrations (executed = commanded) are unchanged."""
    from cmpjax.methods.gipd.methods import orthogonal_executed
    cmd = np.array([[0.5, 0.0, 0.1]] * 2)
    exe = cmd + np.array([0.002, 0.001, -0.003])
    n = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(orthogonal_executed(cmd, exe, n),
                               [[0.502, 0.001, 0.1], [0.5, 0.001, 0.097]], atol=1e-12)
    np.testing.assert_array_equal(orthogonal_executed(cmd, cmd, n), cmd)


def test_rest_start_trains_the_first_window_from_rest(dataset):
    """``rest_start``: each episode's first window starts at rest (zero pose rates, the target refitted
    so its velocity starts at 0, by finite differences of the decoded target) and moves on to the
    label; every other window is the same as without it."""
    first = np.asarray(dataset.start) == 0
    assert first.sum() == 4 and float(np.abs(np.asarray(dataset.boundary.pdot)[first]).max()) > 1e-3
    b_off, X_off = gp.training_targets(CFG, dataset, jax.random.PRNGKey(0))
    b_on, X_on = gp.training_targets(dataclasses.replace(CFG, rest_start=True), dataset, jax.random.PRNGKey(0))
    assert float(np.abs(np.asarray(b_on.pdot)[first]).max()) == 0.0 and float(np.abs(np.asarray(b_on.omega)[first]).max()) == 0.0
    np.testing.assert_array_equal(np.asarray(X_on)[~first], np.asarray(X_off)[~first])
    fine = jnp.arange(0.0, 0.011, 0.001, dtype=jnp.float32)
    theta = gip.fit(gip.unvectorize(X_on, b_on), b_on, jnp.asarray(CFG.times, jnp.float32), CFG.gip)
    p = np.asarray(gip.decode(theta, b_on, fine, CFG.gip).p)[first]
    v0 = np.linalg.norm(p[:, 1] - p[:, 0], axis=-1) / 1e-3
    v_label = np.linalg.norm(np.asarray(dataset.boundary.pdot)[first], axis=-1)
    assert np.all(v0 < 0.05 * v_label)
    label = gip.unvectorize(dataset.X0, dataset.boundary)
    end = np.linalg.norm(np.asarray(gip.unvectorize(X_on, b_on).p - label.p)[first, -1], axis=-1)
    assert np.all(end < 2e-3)


def test_the_experiment_config_gives_chart_noise_to_gipd_and_not_to_dp():
    """GIPD's training boundaries get chart-only noise by default (K_b, n_b; position and rotation
    untouched); DP trains on the unperturbed boundaries unless ``dp.boundary_noise_prob`` says so;
    a share outside [0, 1] is refused by name."""
    from cmpjax.harness import config as hconfig
    from cmpjax.harness.config import ConfigError
    from cmpjax.methods.gipd.config import GIPDConfig
    from cmpjax.methods.gipd.methods import DP, GIPD

    def built(cfg):
        ctx = SimpleNamespace(cfg=cfg, task=SimpleNamespace(policy_dt=0.1))
        return GIPD._policy_config(ctx, 19, None), DP._policy_config(ctx, 19, None)

    g, d = built(GIPDConfig())
    assert g.boundary_noise_prob == 0.5 and g.boundary_noise[:2] == (0.0, 0.0) and min(g.boundary_noise[2:]) > 0
    assert d.boundary_noise_prob == 0.0 and d.head == "trajectory"
    _, d = built(hconfig.updated(GIPDConfig(), {"dp.boundary_noise_prob": 0.25}))
    assert d.boundary_noise_prob == 0.25
    with pytest.raises(ConfigError, match="dp.boundary_noise_prob"):
        hconfig.updated(GIPDConfig(), {"dp.boundary_noise_prob": 1.5})
