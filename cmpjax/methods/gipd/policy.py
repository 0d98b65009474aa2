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

The network is conditioned on the flattened standardised observation history and on the boundary
velocity coordinates ``Xdot_b`` (15; reconstruction: the decoder uses them, so the network sees them).
"""
from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cmpjax.io import checkpoints
from cmpjax.learn import diffusion, nets
from cmpjax.methods.gipd import data as gdata
from cmpjax.methods.gipd.loss import LossWeights, geometric_loss
from cmpjax.primitives import gip, prodmp

HEADS = ("gip", "trajectory")
DP_DIM = 6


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

    def __post_init__(self):
        if self.head not in HEADS:
            raise ValueError(f"head must be one of {HEADS}, got {self.head!r}")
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
    """Width of the network conditioning: ``h_o D`` (+ 15 boundary rates with ``cond_rates``)."""
    return config.h_o * config.obs_dim + (gip.DIM if config.cond_rates else 0)


def _cond(config: PolicyConfig, stats: gdata.Stats, obs, b: gip.GIPBoundary):
    """Network conditioning ``(..., cond_dim)``: standardised history (and boundary velocities)."""
    o = stats.obs.normalize(obs)
    o = o.reshape(o.shape[:-2] + (-1,))
    if not config.cond_rates:
        return o
    _, xd = gip.boundary_coords(b)
    return jnp.concatenate([o, xd.astype(o.dtype)], axis=-1)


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
        return out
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


def make_loss(config: PolicyConfig, stats: gdata.Stats, weights: LossWeights = LossWeights()):
    """``loss_fn(variables, batch, key) -> (loss, metrics)`` for :func:`cmpjax.learn.train.train`.

    ``batch`` is a :class:`~cmpjax.methods.gipd.data.GIPDataset` minibatch. A step ``k`` and noise are
    drawn per example, ``z_k`` by eq. 12 from the standardised target; GIP head: eq. 16 between the
    decoded estimate and the target GIP ``V^-1(X^0)``; DP head: mean squared error of the standardised
    x0 estimate.
    """
    _check_stats(config, stats)
    sched = make_schedule(config)
    st = _state_stats(config, stats)

    def loss_fn(variables, batch: gdata.GIPDataset, key):
        b = batch.boundary
        X_rel = batch.X0 - gdata.position_offset(b)
        z0 = st.normalize(X_rel[..., :config.state_dim])
        k_key, e_key = jax.random.split(key)
        k = jax.random.randint(k_key, z0.shape[:1], 0, sched.num_steps)
        z_k = diffusion.q_sample(sched, z0, k, jax.random.normal(e_key, z0.shape, z0.dtype))
        z0_hat = x0_estimate(variables, config, stats, z_k, k, _cond(config, stats, batch.obs, b), b)
        if config.head == "trajectory":
            mse = jnp.mean((z0_hat - z0) ** 2)
            return mse, {"mse": mse}
        pred = to_trajectory(config, stats, z0_hat, b)
        target = gip.unvectorize(batch.X0, b)
        return geometric_loss(pred, target, batch.nu, batch.gamma, weights)

    return loss_fn


def sample(policy: Policy, obs, boundary: gip.GIPBoundary, key, steps: int | None = None,
           method: str | None = None, eta: float = 0.0) -> gip.GIPTrajectory:
    """Sample a nominal GIP ``G^0_t = pi_theta(O_t)`` (GIPD eqs. 1, 12-15) for a batch of worlds.

    Args:
      policy: trained :class:`Policy`.
      obs: raw observation histories ``(*B, h_o, D)``.
      boundary: :class:`~cmpjax.primitives.gip.GIPBoundary` with leading axes ``B`` (its time is
        ignored: the horizon starts at the boundary).
      key: PRNG key (one for the batch; each world gets independent noise).
      steps, method: reverse steps and ``"ddim"``/``"ddpm"`` (default: the config's); eta: DDIM noise.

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
    cond = _cond(config, policy.stats, obs, boundary)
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
