"""GIPD diffusion policy: denoiser -> ProDMP parameters -> geometric decode -> x0 estimate -> DDPM/DDIM.

GIPD Sec. III-C. The diffusion state is the dense horizon ``X`` (GIPD eq. 12), standardised relative
to the boundary position (:mod:`cmpjax.methods.gipd.data`). At each reverse step the U-Net
(:class:`cmpjax.learn.nets.ConditionalUnet1D` with a :class:`~cmpjax.learn.nets.ParamHead`) predicts
the ProDMP parameters ``Theta`` (eq. 13) from the noisy state, the observation history and the step;
the geometric decoder maps them to the clean estimate ``X^0 = V(D_geom(Theta; s_t))`` (eq. 14), which
drives the DDPM/DDIM update (eq. 15). Every x0 estimate, and so the final sample, is a smooth GIP that
meets the boundary state exactly; the sample is returned on ``R3 x SO(3) x S++ x S2``.

The DP baseline (``head="trajectory"``) uses the same backbone with a dense trajectory head over the
Cartesian pose chunk ``[p - p_b, 2 Log(q q0^-1)]`` (6 channels), trained with the plain x0 MSE in the
standardised space; its samples carry the boundary stiffness and direction unchanged.

The network is conditioned on the flattened standardised observation history, on the boundary
velocity coordinates ``Xdot_b`` (15; reconstruction: the decoder uses them, so the network sees them)
and, with ``cond_boundary``, on the boundary's values (:func:`boundary_features`).

**The plan chain has feedback** (a design choice; the paper does not describe its receding-horizon
chain). At execution each plan starts at the previous plan's commanded end, and its charts
(``q_b, K_b, n_b``) are centred there (eqs. 9-11), so a network that sees only the observation adds
an increment in a chart whose origin it cannot see and the chain integrates its errors (measured:
stiffness and direction drift far outside their labels). Two changes close the loop while keeping
the decoder exact at the boundary (C1 pose joins, C0 stiffness and direction):

1. the network sees where the chart sits: ``[(p_b - p_tcp) / 1 cm, 2 Log(q_b q_tcp^-1) / 0.1 rad,
   Mandel(logm(K_b / k_ref)), n_b]`` against the measured TCP pose;
2. the boundary's stiffness and direction rates are those the chain passes (``chain_rates``:
   ``"pose"`` zeroes them in training too), so they are never out of distribution.

Training boundaries can be perturbed (``boundary_noise_prob`` of them, by ``boundary_noise``
standard deviations of position, rotation, log-stiffness and direction; off in this dataclass) with
the target refitted from there (:func:`gip.fit`). GIPD's experiment config perturbs the chart only
(``K_b, n_b``; half of the windows): the labelled ``K_b, n_b`` of the training boundaries are a
function of the demonstration's time, so a network trained on them alone reads them as a clock, and
at inference the chain's chart turns on that schedule whether the object moves or not (measured
by counterfactual, docs/results/gipd_fidelity.md). Perturbing the position too breaks the closed
loop: the TCP is not perturbed with it, so the network learns that a reference ahead of the TCP is
an error to remove, and the compliance offset that makes the contact force is exactly that.

Fixing the charts per episode (eq. 10's reference ``K0``) was the alternative; it needs the chart
centre apart from the boundary value throughout the decoder, and the conditioning above gives the
network the same information.
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cmpjax.geometry import quaternion as quat
from cmpjax.geometry import sphere, spd
from cmpjax.io import checkpoints
from cmpjax.learn import diffusion, nets
from cmpjax.methods.gipd import data as gdata
from cmpjax.methods.gipd.loss import LossWeights, geometric_loss, geometric_terms
from cmpjax.primitives import gip, prodmp

HEADS = ("gip", "trajectory")
PREDICTIONS = ("sample", "epsilon")
CHAIN_RATES = ("pose", "all")
DP_DIM = 6
BOUNDARY_DIM = 15
P_SCALE = 0.01   # m, unit of the boundary's position offset feature
R_SCALE = 0.1    # rad, unit of its rotation offset feature
X0_CLIP = 4.0    # standardised units: the clean estimate implied by an epsilon prediction is clipped
                 # there (Diffusion Policy clips its [-1, 1]-normalised sample the same way)


@dataclasses.dataclass(frozen=True)
class PolicyConfig:
    """Static policy configuration (hashable).

    Attributes:
      obs_dim: features per observation frame ``D``; h_o: history length (GIPD eq. 2).
      horizon: ``H`` policy-rate samples per primitive (eq. 3); dt: their spacing, s.
      gip: decoder configuration; ``None``: ``GIPConfig(ProDMPConfig(tau=(H-1) dt))``
        (the default of :func:`cmpjax.methods.gipd.labels.horizon_targets`).
      head: ``"gip"`` (GIPD) or ``"trajectory"`` (DP baseline).
      diffusion_steps, schedule: training noise levels, ``"cosine"`` or ``"linear"``.
      sample_steps, method: default reverse process (DDIM with 8 steps).
      down_dims, step_embed_dim, obs_embed_dim, kernel_size, n_groups, head_hidden: network sizes.
      cond_rates: condition the network on the boundary's rates (``Xdot_b``, 15 values) besides the
        observation history. The decoder meets them either way (eq. 8); without them the network
        cannot copy the previous plan's speed into the next one.
      k_ref: N/m, the unit of the stiffness channel (targets and boundaries are ``K / k_ref``; the
        command is ``k_ref K``). Saved with the policy, so it loads without its run's config.
      cond_boundary: condition on the boundary's values against the measured TCP
        (:func:`boundary_features`, 15 values).
      boundary_noise: standard deviations ``(m, rad, log-stiffness, rad)`` of the training-boundary
        perturbation of position, rotation, stiffness and direction; boundary_noise_prob: the share
        of training examples perturbed (0: none).
      chain_rates: the stiffness and direction rates the plan chain passes to the next boundary
        (``"pose"``: none, so training boundaries carry ``Kdot = ndot = 0`` too; ``"all"``).
      prediction: trajectory head only: the network predicts the clean ``"sample"`` or the noise
        ``"epsilon"`` (Diffusion Policy's target).
      rest_start: an episode's first window trains from a boundary at rest (``pdot = omega = 0``,
        its target refitted from there), as every episode starts at inference
        (:func:`cmpjax.methods.gipd.execution.initial_boundary`); off: the rates of the
        demonstration's first policy step (the demonstrator already moving).
    """

    obs_dim: int
    h_o: int = 2
    horizon: int = 16
    dt: float = 0.1
    gip: gip.GIPConfig | None = None
    head: str = "gip"
    diffusion_steps: int = 50
    schedule: str = "cosine"
    sample_steps: int = 8
    method: str = "ddim"
    down_dims: tuple = (32, 64)
    step_embed_dim: int = 32
    obs_embed_dim: int = 64
    kernel_size: int = 5
    n_groups: int = 8
    head_hidden: tuple = (256,)
    cond_rates: bool = True
    k_ref: float = 1.0
    cond_boundary: bool = True
    boundary_noise: tuple = (0.005, 0.05, 0.5, 0.35)
    boundary_noise_prob: float = 0.0
    chain_rates: str = "pose"
    prediction: str = "sample"
    rest_start: bool = False

    def __post_init__(self):
        if self.head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, got {self.head!r}")
        if self.prediction not in PREDICTIONS or (self.head == "gip" and self.prediction != "sample"):
            raise ValueError(f"prediction must be one of {PREDICTIONS} ('sample' for the gip head: its x0 "
                             f"estimate is the decoded primitive), got {self.prediction!r}")
        if self.chain_rates not in CHAIN_RATES:
            raise ValueError(f"chain_rates must be one of {CHAIN_RATES}, got {self.chain_rates!r}")
        noise = tuple(float(x) for x in self.boundary_noise)
        if len(noise) != 4 or min(noise) < 0:
            raise ValueError(f"boundary_noise must be 4 standard deviations >= 0 (m, rad, log-stiffness, rad), "
                             f"got {self.boundary_noise!r}")
        object.__setattr__(self, "boundary_noise", noise)
        if not 0.0 <= float(self.boundary_noise_prob) <= 1.0:
            raise ValueError(f"boundary_noise_prob must be in [0, 1], got {self.boundary_noise_prob!r}")
        if self.schedule not in ("cosine", "linear"):
            raise ValueError(f"schedule must be 'cosine' or 'linear', got {self.schedule!r}")
        if not float(self.k_ref) > 0:
            raise ValueError(f"k_ref must be > 0 N/m, got {self.k_ref!r}")
        for name in ("obs_dim", "h_o", "horizon", "diffusion_steps", "sample_steps"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        if self.gip is None:
            object.__setattr__(self, "gip", gip.GIPConfig(prodmp.ProDMPConfig(tau=(self.horizon - 1) * float(self.dt))))
        object.__setattr__(self, "down_dims", tuple(self.down_dims))
        object.__setattr__(self, "head_hidden", tuple(self.head_hidden))

    @property
    def state_dim(self) -> int:
        return gip.DIM if self.head == "gip" else DP_DIM

    @property
    def times(self) -> np.ndarray:
        return np.arange(self.horizon) * float(self.dt)

    def to_json(self) -> dict:
        d = dataclasses.asdict(self)
        d["gip"] = {"prodmp": {f.name: getattr(self.gip.prodmp, f.name) for f in dataclasses.fields(self.gip.prodmp)}}
        return d

    @classmethod
    def from_json(cls, d: dict) -> "PolicyConfig":
        d = dict(d)
        if "k_ref" not in d:
            raise ValueError("this policy was saved without its stiffness unit k_ref (an older cmpjax); retrain it")
        d.setdefault("cond_boundary", False)   # saved before the boundary conditioning existed
        d["gip"] = gip.GIPConfig(prodmp.ProDMPConfig(**d["gip"]["prodmp"]))
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})


def make_schedule(config: PolicyConfig) -> diffusion.Schedule:
    if config.schedule == "cosine":
        return diffusion.cosine_schedule(config.diffusion_steps)
    return diffusion.linear_schedule(config.diffusion_steps, 1e-4, min(0.999, 20.0 / config.diffusion_steps))


def make_network(config: PolicyConfig) -> nets.ConditionalUnet1D:
    """The U-Net with the GIP-parameter head (``15 (N+1)`` outputs) or the DP trajectory head."""
    if config.head == "gip":
        head = nets.ParamHead(gip.DIM * config.gip.n_params, hidden=config.head_hidden)
    else:
        head = nets.TrajectoryHead(DP_DIM, config.kernel_size, config.n_groups)
    return nets.ConditionalUnet1D(head=head, down_dims=config.down_dims, step_embed_dim=config.step_embed_dim,
                                  obs_embed_dim=config.obs_embed_dim, kernel_size=config.kernel_size,
                                  n_groups=config.n_groups)


@struct.dataclass
class Policy:
    """Trained policy: network ``variables``, train-split ``stats`` and the static ``config``."""

    variables: Any
    stats: gdata.Stats
    config: PolicyConfig = struct.field(pytree_node=False)


def cond_dim(config: PolicyConfig) -> int:
    """Width of the network conditioning: ``h_o D`` (+ 15 boundary rates with ``cond_rates``, + 15
    boundary values with ``cond_boundary``)."""
    return (config.h_o * config.obs_dim + (gip.DIM if config.cond_rates else 0)
            + (BOUNDARY_DIM if config.cond_boundary else 0))


def boundary_features(b: gip.GIPBoundary, tcp_p, tcp_q):
    """Where the plan's charts sit, ``(..., 15)``: ``[(p_b - p_tcp) / P_SCALE, 2 Log(q_b q_tcp^-1) /
    R_SCALE, Mandel(logm(K_b)), n_b]`` (``K_b`` in units of ``k_ref``; ``tcp_p (..., 3)`` m, ``tcp_q
    (..., 4)`` the measured TCP pose)."""
    dp = (b.p - tcp_p) / P_SCALE
    dr = quat.log_at(tcp_q, b.q) / R_SCALE
    return jnp.concatenate([dp, dr, spd.to_mandel(spd.logm(b.K)), b.n], axis=-1)


def _cond(config: PolicyConfig, stats: gdata.Stats, obs, b: gip.GIPBoundary, tcp_p=None, tcp_q=None):
    """Network conditioning ``(..., cond_dim)``: standardised history (and boundary velocities and
    values; the TCP pose defaults to the boundary's own)."""
    o = stats.obs.normalize(obs)
    parts = [o.reshape(o.shape[:-2] + (-1,))]
    if config.cond_rates:
        parts.append(gip.boundary_coords(b)[1])
    if config.cond_boundary:
        parts.append(boundary_features(b, b.p if tcp_p is None else tcp_p, b.q if tcp_q is None else tcp_q))
    return jnp.concatenate([x.astype(parts[0].dtype) for x in parts], axis=-1)


def chain_boundary(b: gip.GIPBoundary, rates: str) -> gip.GIPBoundary:
    """``b`` with the rates the plan chain passes (``"pose"``: ``Kdot = ndot = 0``)."""
    if rates == "all":
        return b
    return b.replace(Kdot=jnp.zeros_like(b.Kdot), ndot=jnp.zeros_like(b.ndot))


def rest_boundary(b: gip.GIPBoundary, first) -> gip.GIPBoundary:
    """``b (M,)`` with zero pose rates (``pdot``, ``omega``) where ``first (M,)`` (bool) is True."""
    still = lambda x: jnp.where(first[:, None], jnp.zeros_like(x), x)
    return b.replace(pdot=still(b.pdot), omega=still(b.omega))


def perturb_boundary(key, b: gip.GIPBoundary, noise, prob) -> gip.GIPBoundary:
    """Training-boundary augmentation: with probability ``prob`` per example, ``p + s_p e``,
    ``Exp_q(s_r e)``, ``L expm(s_K S) L^T`` (``K = L L^T``, ``S`` symmetric with unit-variance
    entries: a log-stiffness perturbation) and ``Exp_n(s_n P_n e)``; ``noise = (s_p, s_r, s_K, s_n)``.
    Leading axes of ``b`` are the examples."""
    s_p, s_r, s_K, s_n = noise
    kk = jax.random.split(key, 5)
    lead = b.p.shape[:-1]
    on = jax.random.bernoulli(kk[0], prob, lead)
    p = b.p + s_p * jax.random.normal(kk[1], b.p.shape, b.p.dtype)
    q = quat.exp_at(b.q, s_r * jax.random.normal(kk[2], lead + (3,), b.p.dtype))
    E = jax.random.normal(kk[3], lead + (3, 3), b.p.dtype)
    eye = jnp.eye(3, dtype=E.dtype)
    S = s_K * ((E + jnp.swapaxes(E, -1, -2)) / jnp.sqrt(2.0) * (1 - eye) + E * eye)   # every entry std s_K
    L = jnp.linalg.cholesky(b.K)
    K = spd.exp_at(b.K, L @ S @ jnp.swapaxes(L, -1, -2))
    n = sphere.exp_at(b.n, sphere.project_tangent(b.n, s_n * jax.random.normal(kk[4], b.n.shape, b.p.dtype)))
    pick = lambda new, old: jnp.where(on.reshape(lead + (1,) * (new.ndim - len(lead))), new, old)
    return b.replace(p=pick(p, b.p), q=pick(q, b.q), K=pick(K, b.K), n=pick(n, b.n))


def _relative_boundary(b: gip.GIPBoundary) -> gip.GIPBoundary:
    return b.replace(p=jnp.zeros_like(b.p))


def _basis(config: PolicyConfig):
    return gip.basis(jnp.asarray(config.times, jnp.float32), 0.0, config.gip)


def _state_stats(config: PolicyConfig, stats: gdata.Stats) -> gdata.Normalizer:
    d = config.state_dim
    return gdata.Normalizer(stats.X.mean[..., :d], stats.X.std[..., :d])


def x0_estimate(variables, config: PolicyConfig, stats: gdata.Stats, z_k, k, cond, b: gip.GIPBoundary):
    """Clean estimate in the standardised state space, ``(..., H, state_dim)`` (GIPD eqs. 13-14).

    GIP head: ``Theta = mean + std * f(z_k, O, k)``, ``X^0 = decode_coords(Theta; s_t)`` relative to
    ``p_b``, then standardised. DP head: the network output itself.
    """
    out = make_network(config).apply(variables, z_k, k, cond)
    if config.head == "trajectory":
        if config.prediction == "sample":
            return out
        ab = make_schedule(config).alpha_bars[k].astype(z_k.dtype)
        ab = jnp.reshape(ab, jnp.shape(ab) + (1,) * (z_k.ndim - jnp.ndim(ab)))
        return jnp.clip((z_k - jnp.sqrt(1.0 - ab) * out) / jnp.sqrt(ab), -X0_CLIP, X0_CLIP)
    theta = stats.theta.denormalize(out.reshape(out.shape[:-1] + (gip.DIM, config.gip.n_params)))
    X_rel = gip.decode_coords_with_basis(gip.GIPParams.unstack(theta), _relative_boundary(b), _basis(config))
    return stats.X.normalize(X_rel)


def to_trajectory(config: PolicyConfig, stats: gdata.Stats, z0, b: gip.GIPBoundary) -> gip.GIPTrajectory:
    """Standardised state ``(..., H, state_dim)`` -> :class:`GIPTrajectory` on the manifolds (eqs. 9-11)."""
    X = _state_stats(config, stats).denormalize(z0)
    if config.head == "trajectory":
        pad = jnp.zeros(X.shape[:-1] + (gip.DIM - DP_DIM,), X.dtype)  # K = K_b, n = n_b
        X = jnp.concatenate([X, pad], axis=-1)
    return gip.unvectorize(X + gdata.position_offset(b), b)


def _check_stats(config: PolicyConfig, stats: gdata.Stats) -> None:
    want = {"obs": (config.obs_dim,), "X": (gip.DIM,), "theta": (gip.DIM, config.gip.n_params)}
    for name, shape in want.items():
        got = tuple(getattr(stats, name).mean.shape)
        if got != shape:
            raise ValueError(f"stats.{name} must have shape {shape} for this PolicyConfig, got {got} "
                             f"(dataset built with another obs_dim or GIPConfig.n_basis?)")


def init_policy(key, config: PolicyConfig, stats: gdata.Stats) -> Policy:
    """Fresh network variables for ``config`` (see :func:`cmpjax.learn.nets.init_params`)."""
    _check_stats(config, stats)
    z = jnp.zeros((1, config.horizon, config.state_dim))
    cond = jnp.zeros((1, cond_dim(config)))
    return Policy(variables=nets.init_params(make_network(config), key, z, jnp.zeros(1, jnp.int32), cond),
                  stats=stats, config=config)


def training_targets(config: PolicyConfig, batch: gdata.GIPDataset, key):
    """``(boundary, X0 (M, H, 15))`` a minibatch trains on: each boundary with the chain's rates
    (:func:`chain_boundary`), at rest in an episode's first window with ``config.rest_start``
    (:func:`rest_boundary`), perturbed with probability ``config.boundary_noise_prob``
    (:func:`perturb_boundary`), and the target refitted from it (GIP head: the least-squares GIP from
    that boundary to the labelled horizon, :func:`gip.fit`, so it starts exactly there; DP head: the
    same chunk in the new boundary's coordinates). Positions absolute."""
    b0 = batch.boundary
    label = gip.unvectorize(batch.X0, b0)
    b = chain_boundary(b0.replace(t=jnp.zeros((), b0.p.dtype)), config.chain_rates)   # horizons start at 0
    if config.rest_start:
        b = rest_boundary(b, batch.start == 0)
    if config.boundary_noise_prob > 0:
        b = perturb_boundary(key, b, config.boundary_noise, config.boundary_noise_prob)
    if config.head == "trajectory":
        return b, gip.vectorize(label, b)
    theta = gip.fit(label, b, jnp.asarray(config.times, jnp.float32), config.gip)
    return b, gip.decode_coords_with_basis(theta, b, _basis(config))


def training_stats(config: PolicyConfig, train: gdata.GIPDataset, key, min_std: float = 1e-3) -> gdata.Stats:
    """:func:`gdata.compute_stats` over the train split together with one draw of its training
    targets (:func:`training_targets`), so the standardisation covers the perturbed boundaries the
    network trains on."""
    b, X0 = training_targets(config, train, key)
    theta = gdata.relative_theta(gip.fit(gip.unvectorize(X0, b), b, jnp.asarray(config.times, jnp.float32),
                                         config.gip), b)
    aug = train.replace(boundary=b.replace(t=train.boundary.t), X0=X0, theta=theta)
    return gdata.compute_stats(jax.tree_util.tree_map(lambda x, y: jnp.concatenate([x, y]), train, aug), min_std)


def make_loss(config: PolicyConfig, stats: gdata.Stats, weights: LossWeights = LossWeights()):
    """``loss_fn(variables, batch, key) -> (loss, metrics)`` for :func:`cmpjax.learn.train.train`.

    ``batch`` is a :class:`~cmpjax.methods.gipd.data.GIPDataset` minibatch. Each example's boundary
    gets the chain's rates (:func:`chain_boundary`) and, with ``config.boundary_noise_prob``, a
    perturbation (:func:`perturb_boundary`); the target is refitted from that boundary
    (:func:`gip.fit`). A step ``k`` and noise are drawn per example, ``z_k`` by eq. 12 from the
    standardised target; GIP head: eq. 16 (with ``weights``, e.g. :func:`loss.balanced_weights`)
    between the decoded estimate and the target GIP; DP head: mean squared error of the standardised
    x0 estimate, or of the noise with ``prediction="epsilon"``.
    """
    _check_stats(config, stats)
    sched = make_schedule(config)
    st = _state_stats(config, stats)

    def loss_fn(variables, batch: gdata.GIPDataset, key):
        b_key, k_key, e_key = jax.random.split(key, 3)
        b, X0 = training_targets(config, batch, b_key)
        z0 = st.normalize((X0 - gdata.position_offset(b))[..., :config.state_dim])
        k = jax.random.randint(k_key, z0.shape[:1], 0, sched.num_steps)
        eps = jax.random.normal(e_key, z0.shape, z0.dtype)
        z_k = diffusion.q_sample(sched, z0, k, eps)
        cond = _cond(config, stats, batch.obs, b, batch.tcp_p, batch.tcp_q)
        if config.head == "trajectory":
            if config.prediction == "epsilon":
                mse = jnp.mean((make_network(config).apply(variables, z_k, k, cond) - eps) ** 2)
            else:
                mse = jnp.mean((x0_estimate(variables, config, stats, z_k, k, cond, b) - z0) ** 2)
            return mse, {"mse": mse}
        pred = to_trajectory(config, stats, x0_estimate(variables, config, stats, z_k, k, cond, b), b)
        return geometric_loss(pred, gip.unvectorize(X0, b), batch.nu, batch.gamma, weights)

    return loss_fn


def gradient_shares(variables, config: PolicyConfig, stats: gdata.Stats, batch: gdata.GIPDataset,
                    weights: LossWeights, key, max_level: int | None = None) -> dict:
    """Each weighted term's share of eq. 16's gradient on ``batch``: ``|grad lambda_i L_i|`` over the
    sum of the four norms (GIP head). ``max_level`` caps the drawn noise levels (e.g. low noise,
    where the estimate tracks the target); the training targets are drawn as in :func:`make_loss`."""
    sched = make_schedule(config)
    b_key, k_key, e_key = jax.random.split(key, 3)
    b, X0 = training_targets(config, batch, b_key)
    z0 = _state_stats(config, stats).normalize((X0 - gdata.position_offset(b))[..., :config.state_dim])
    k = jax.random.randint(k_key, z0.shape[:1], 0, sched.num_steps if max_level is None else max_level)
    z_k = diffusion.q_sample(sched, z0, k, jax.random.normal(e_key, z0.shape, z0.dtype))
    cond = _cond(config, stats, batch.obs, b, batch.tcp_p, batch.tcp_q)
    target = gip.unvectorize(X0, b)

    def term(v, name):
        pred = to_trajectory(config, stats, x0_estimate(v, config, stats, z_k, k, cond, b), b)
        t = geometric_terms(pred, target, batch.nu, batch.gamma, weights.eps)
        return getattr(weights, "lambda_" + name[2:]) * jnp.mean(t[name])

    norms = {}
    for name in ("L_p", "L_R", "L_K", "L_n"):
        g = jax.grad(term)(variables, name)
        norms[name] = float(jnp.sqrt(sum(jnp.sum(x ** 2) for x in jax.tree_util.tree_leaves(g))))
    total = sum(norms.values())
    return {k: v / total for k, v in norms.items()}


def sample(policy: Policy, obs, boundary: gip.GIPBoundary, key, steps: int | None = None,
           method: str | None = None, eta: float = 0.0, tcp_p=None, tcp_q=None) -> gip.GIPTrajectory:
    """Sample a nominal GIP ``G^0_t = pi_theta(O_t)`` (GIPD eqs. 1, 12-15) for a batch of worlds.

    Args:
      policy: trained :class:`Policy`.
      obs: raw observation histories ``(*B, h_o, D)``.
      boundary: :class:`~cmpjax.primitives.gip.GIPBoundary` with leading axes ``B`` (its time is
        ignored: the horizon starts at the boundary).
      key: PRNG key (one for the batch; each world gets independent noise).
      steps, method: reverse steps and ``"ddim"``/``"ddpm"`` (default: the config's); eta: DDIM noise.
      tcp_p, tcp_q: the measured TCP pose ``(*B, 3)``, ``(*B, 4)`` for the boundary conditioning
        (:func:`boundary_features`; default: the boundary's own pose).

    Returns:
      :class:`GIPTrajectory` with ``p (*B, H, 3)``, ``q (*B, H, 4)``, ``K (*B, H, 3, 3)``, ``n (*B, H, 3)``
      at the policy times ``i dt``. Jit with ``steps``/``method`` static (see :data:`jit_sample`).
    """
    config = policy.config
    steps = config.sample_steps if steps is None else steps
    method = config.method if method is None else method
    obs = jnp.asarray(obs)
    if obs.ndim < 2 or obs.shape[-2:] != (config.h_o, config.obs_dim):
        raise ValueError(f"obs must have shape (..., {config.h_o}, {config.obs_dim}), got {obs.shape}")
    batch = obs.shape[:-2]
    cond = _cond(config, policy.stats, obs, boundary, tcp_p, tcp_q)
    sched = make_schedule(config)

    def x0_fn(z, k):
        return x0_estimate(policy.variables, config, policy.stats, z, k, cond, boundary)

    z_init = jax.random.normal(key, batch + (config.horizon, config.state_dim), jnp.float32)
    z0 = diffusion.sample(x0_fn, sched, z_init, jax.random.fold_in(key, 1), steps=steps, method=method, eta=eta)
    return to_trajectory(config, policy.stats, z0, boundary)


jit_sample = jax.jit(sample, static_argnames=("steps", "method"))


def save_policy(path, policy: Policy, extra: dict | None = None) -> None:
    """Write the policy (variables + stats + config JSON) as one checkpoint folder."""
    meta = {"config": policy.config.to_json(), "stats": gdata.stats_to_json(policy.stats), **(extra or {})}
    checkpoints.save(path, {"variables": policy.variables}, meta)


def load_policy(path) -> tuple[Policy, dict]:
    """Inverse of :func:`save_policy`: ``(policy, metadata)``."""
    raw, meta = checkpoints.restore(path)
    config = PolicyConfig.from_json(meta["config"])
    stats = gdata.stats_from_json(meta["stats"])
    variables = _as_like(raw["variables"], init_shapes(config))
    return Policy(variables=variables, stats=stats, config=config), meta


def init_shapes(config: PolicyConfig):
    """Abstract shapes of the network variables of ``config`` (no compile)."""
    z = jnp.zeros((1, config.horizon, config.state_dim))
    cond = jnp.zeros((1, cond_dim(config)))
    return jax.eval_shape(make_network(config).init, jax.random.PRNGKey(0), z, jnp.zeros(1, jnp.int32), cond)


def _as_like(raw, like):
    """Match restored nested dicts to the structure of ``like`` (same keys), as float arrays."""
    if isinstance(like, dict):
        return {k: _as_like(raw[k], v) for k, v in like.items()}
    return jnp.asarray(raw, like.dtype)
