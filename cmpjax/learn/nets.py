"""Denoiser networks (flax linen): a FiLM-conditioned 1-D temporal U-Net with pluggable heads.

The backbone follows Diffusion Policy's ``ConditionalUnet1D`` (Chi et al. 2023): residual blocks of
``Conv1d -> GroupNorm -> Mish`` whose features are modulated per channel (FiLM, ``scale * h + bias``)
by a conditioning vector made of a sinusoidal diffusion-step embedding and an observation embedding;
a down path with stride-2 convolutions, a bottleneck and an up path with skip connections.

Heads (GIPD eq. 13 and the DP baseline):

- :class:`TrajectoryHead` maps the final features to a dense ``(T, out_dim)`` trajectory (DP baseline:
  the x0 or noise prediction in the trajectory space).
- :class:`ParamHead` pools the final features over time, concatenates the conditioning vector and
  maps through an MLP to a flat parameter vector (GIPD: the ProDMP parameters ``Theta`` of eq. 13,
  ``n_basis * dims + goal`` per channel, laid out by the caller).

Default sizes are small (CPU training of a few thousand steps in minutes); raise ``down_dims`` and the
embedding sizes for a GPU. Inputs may have any leading batch axes; ``T`` need not be a power of two
(it is edge-padded to a multiple of ``2 ** (len(down_dims) - 1)`` and cropped back).
"""
from __future__ import annotations

import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


def mish(x):
    """Mish activation ``x * tanh(softplus(x))``."""
    return x * jnp.tanh(jax.nn.softplus(x))


def sinusoidal_embedding(k: jnp.ndarray, dim: int, max_period: float = 10000.0) -> jnp.ndarray:
    """Transformer-style embedding of the diffusion step: ``[sin(k w_j), cos(k w_j)]``, ``(..., dim)``.

    ``w_j = max_period ** (-j / (dim/2 - 1))``, ``j = 0 .. dim/2 - 1`` (as Diffusion Policy).
    """
    if dim % 2 or dim < 4:
        raise ValueError(f"dim must be even and >= 4, got {dim!r}")
    half = dim // 2
    freqs = jnp.exp(-math.log(max_period) * jnp.arange(half) / (half - 1))
    arg = jnp.asarray(k, jnp.float32)[..., None] * freqs
    return jnp.concatenate([jnp.sin(arg), jnp.cos(arg)], axis=-1)


class Conv1dBlock(nn.Module):
    """``Conv1d -> GroupNorm -> Mish`` on ``(B, T, C)``."""

    features: int
    kernel_size: int = 5
    n_groups: int = 8

    @nn.compact
    def __call__(self, x):
        x = nn.Conv(self.features, (self.kernel_size,), padding="SAME")(x)
        x = nn.GroupNorm(num_groups=min(self.n_groups, self.features))(x)
        return mish(x)


class ConditionalResidualBlock1D(nn.Module):
    """Two conv blocks with FiLM of the first by ``cond`` and a (1x1-projected) residual."""

    features: int
    kernel_size: int = 5
    n_groups: int = 8

    @nn.compact
    def __call__(self, x, cond):
        h = Conv1dBlock(self.features, self.kernel_size, self.n_groups)(x)
        film = nn.Dense(2 * self.features)(mish(cond))  # (B, 2C)
        scale, bias = jnp.split(film, 2, axis=-1)
        h = scale[:, None, :] * h + bias[:, None, :]
        h = Conv1dBlock(self.features, self.kernel_size, self.n_groups)(h)
        res = x if x.shape[-1] == self.features else nn.Conv(self.features, (1,))(x)
        return h + res


class MLP(nn.Module):
    """Dense layers with Mish between them (none after the last)."""

    features: Sequence[int]

    @nn.compact
    def __call__(self, x):
        for i, f in enumerate(self.features):
            x = nn.Dense(f)(x)
            if i < len(self.features) - 1:
                x = mish(x)
        return x


class TrajectoryHead(nn.Module):
    """Dense trajectory head ``(B, T, C) -> (B, T, out_dim)`` (Diffusion Policy's final conv)."""

    out_dim: int
    kernel_size: int = 5
    n_groups: int = 8

    @nn.compact
    def __call__(self, h, cond):
        del cond
        h = Conv1dBlock(h.shape[-1], self.kernel_size, self.n_groups)(h)
        return nn.Conv(self.out_dim, (1,))(h)


class ParamHead(nn.Module):
    """Flat parameter head: mean+max pooling over time, concat ``cond``, MLP to ``(B, out_dim)``.

    GIPD eq. 13: ``out_dim`` is the size of the flat ProDMP parameter vector ``Theta``. The last layer
    is zero-initialised scaled by ``out_scale`` so an untrained head predicts ``Theta ~ 0`` (the
    boundary-only GIP) rather than a random primitive (reconstruction; configurable).
    """

    out_dim: int
    hidden: Sequence[int] = (256,)
    out_scale: float = 1e-2

    @nn.compact
    def __call__(self, h, cond):
        pooled = jnp.concatenate([h.mean(axis=1), h.max(axis=1), cond], axis=-1)
        z = MLP(tuple(self.hidden))(pooled)
        z = mish(z)
        init = nn.initializers.variance_scaling(self.out_scale**2, "fan_in", "truncated_normal")
        return nn.Dense(self.out_dim, kernel_init=init)(z)


class SpectrogramEncoder(nn.Module):
    """Small 2-D CNN over per-channel time-frequency maps: ``(*B, frames, bins, C) -> (*B, out_dim)``.

    ``Conv 3x3 stride 2 -> GroupNorm -> Mish`` per entry of ``features``, flattened (the maps'
    positions in time and frequency kept) and mapped by a dense layer. A small stand-in for the ResNet
    that ACP (Hou et al. 2024) runs over its wrench spectrogram (reconstruction: sized for CPU training).
    """

    out_dim: int = 64
    features: Sequence[int] = (16, 32)
    n_groups: int = 8

    @nn.compact
    def __call__(self, x):
        x = jnp.asarray(x)
        if x.ndim < 3:
            raise ValueError(f"x must have shape (..., frames, bins, C), got {x.shape}")
        batch = x.shape[:-3]
        h = x.reshape((-1,) + x.shape[-3:])
        for f in self.features:
            h = nn.Conv(f, (3, 3), strides=(2, 2), padding="SAME")(h)
            h = mish(nn.GroupNorm(num_groups=min(self.n_groups, f))(h))
        h = nn.Dense(self.out_dim)(h.reshape(h.shape[0], -1))
        return h.reshape(batch + (self.out_dim,))


class ConditionalUnet1D(nn.Module):
    """FiLM-conditioned 1-D temporal U-Net denoiser with a pluggable head (Chi et al. 2023).

    Call ``(x, k, obs_cond) -> head output``:

    - ``x``: noisy trajectory ``(*B, T, D)``.
    - ``k``: diffusion steps, int, shape ``B`` or scalar.
    - ``obs_cond``: flat observation features ``(*B, F)`` (e.g. the flattened, normalised history of
      GIPD eq. 2); encoded by an MLP to ``obs_embed_dim`` when ``obs_embed_dim > 0``, else used as is.

    Returns the head's output with leading axes ``B``: ``(*B, T, out_dim)`` for :class:`TrajectoryHead`,
    ``(*B, out_dim)`` for :class:`ParamHead`.
    """

    head: nn.Module
    down_dims: Sequence[int] = (32, 64, 128)
    step_embed_dim: int = 32
    obs_embed_dim: int = 64
    kernel_size: int = 5
    n_groups: int = 8

    @nn.compact
    def __call__(self, x, k, obs_cond):
        x = jnp.asarray(x)
        if x.ndim < 2:
            raise ValueError(f"x must have shape (..., T, D), got {x.shape}")
        batch = x.shape[:-2]
        t_len = x.shape[-2]
        x = x.reshape((-1,) + x.shape[-2:])
        n = x.shape[0]
        k = jnp.broadcast_to(jnp.asarray(k), batch).reshape(n)
        obs_cond = jnp.asarray(obs_cond)
        if obs_cond.shape[:-1] != batch:
            obs_cond = jnp.broadcast_to(obs_cond, batch + obs_cond.shape[-1:])
        obs_cond = obs_cond.reshape(n, -1).astype(x.dtype)

        # conditioning: step embedding (sinusoid -> MLP) and observation embedding
        s = MLP((4 * self.step_embed_dim, self.step_embed_dim))(sinusoidal_embedding(k, self.step_embed_dim))
        o = MLP((2 * self.obs_embed_dim, self.obs_embed_dim))(obs_cond) if self.obs_embed_dim > 0 else obs_cond
        cond = jnp.concatenate([s, o], axis=-1)

        # pad T to a multiple of the total down-sampling factor
        factor = 2 ** (len(self.down_dims) - 1)
        t_pad = -t_len % factor
        h = jnp.pad(x, ((0, 0), (0, t_pad), (0, 0)), mode="edge") if t_pad else x

        kw = dict(kernel_size=self.kernel_size, n_groups=self.n_groups)
        skips = []
        for i, f in enumerate(self.down_dims):
            h = ConditionalResidualBlock1D(f, **kw)(h, cond)
            h = ConditionalResidualBlock1D(f, **kw)(h, cond)
            skips.append(h)
            if i < len(self.down_dims) - 1:
                h = nn.Conv(f, (3,), strides=(2,), padding=((1, 1),))(h)  # Downsample1d
        mid = self.down_dims[-1]
        h = ConditionalResidualBlock1D(mid, **kw)(h, cond)
        h = ConditionalResidualBlock1D(mid, **kw)(h, cond)
        for i, f in reversed(list(enumerate(self.down_dims[:-1]))):
            h = jnp.concatenate([h, skips[i + 1]], axis=-1)
            h = ConditionalResidualBlock1D(f, **kw)(h, cond)
            h = ConditionalResidualBlock1D(f, **kw)(h, cond)
            h = nn.ConvTranspose(f, (4,), strides=(2,), padding="SAME")(h)  # Upsample1d
        h = h[:, :t_len]

        out = self.head(h, cond)
        return out.reshape(batch + out.shape[1:])


def init_params(model: nn.Module, key: jnp.ndarray, *example_inputs):
    """``model.init(key, *example_inputs)`` jitted, compiled without expensive XLA passes on CPU.

    Initialisation runs once, but compiling its dozens of PRNG draws with full optimisation costs
    tens of seconds on a small CPU; the result is the same pytree of variables.
    """
    lowered = jax.jit(model.init).lower(key, *example_inputs)
    opts = {}
    if jax.default_backend() == "cpu":
        opts = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}
    return lowered.compile(compiler_options=opts)(key, *example_inputs)


def count_params(params) -> int:
    """Total number of scalars in a parameter pytree."""
    return int(sum(p.size for p in jax.tree_util.tree_leaves(params)))
