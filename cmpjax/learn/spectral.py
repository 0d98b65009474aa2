"""Spectral wrench features for the contact classifier (uMPC-ART Sec. 3.3, Sec. 4).

Pipeline: blocks of ``window`` consecutive wrench samples, advanced by ``hop`` samples
(overlap ``window - hop``), are multiplied by a Blackman-Harris window and transformed with a
real FFT; the per-channel magnitudes are max-pooled over blocks of ``pool`` frequency bins and
finally scaled to [0, 1] with a min-max scaler fitted on data (the paper uses scikit-learn's
``MinMaxScaler``). The paper gives no numbers for window, overlap or pool size; they are
configurable (reconstruction).

Batch form: :func:`features` maps a stream ``(..., T, C)`` to ``(..., F, n_pool * C)``;
:func:`spectrogram` keeps one unpooled time-frequency map per channel (the ACP baseline's input).
Streaming form for the control loop: :func:`stream_init` / :func:`stream_step` keep a ring of the
last ``window`` samples and emit a feature (with a ``valid`` flag) every ``hop`` samples, equal
to the batch features at the same frames.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from cmpjax._checks import positive, trailing

# 4-term Blackman-Harris coefficients (Harris 1978, -92 dB side lobes).
_BH = (0.35875, 0.48829, 0.14128, 0.01168)


@struct.dataclass
class SpectralParams:
    """Static feature configuration.

    Attributes:
      window: samples per FFT block (static).
      hop: samples between block starts, ``1 <= hop <= window``; overlap = ``window - hop``.
      pool: frequency bins per max-pooling block; the last block may be shorter.
      channels: wrench channels (6 = force + torque).
    """

    window: int = struct.field(pytree_node=False, default=64)
    hop: int = struct.field(pytree_node=False, default=16)
    pool: int = struct.field(pytree_node=False, default=4)
    channels: int = struct.field(pytree_node=False, default=6)

    def __post_init__(self):
        positive("window", self.window)
        positive("pool", self.pool)
        positive("channels", self.channels)
        if not 1 <= self.hop <= self.window:
            raise ValueError(f"hop must be in [1, window={self.window}], got {self.hop}")

    @property
    def n_bins(self) -> int:
        return self.window // 2 + 1

    @property
    def n_pooled(self) -> int:
        return -(-self.n_bins // self.pool)

    @property
    def n_features(self) -> int:
        return self.n_pooled * self.channels


@struct.dataclass
class MinMax:
    """Linear min-max scaler: ``(x - lo) / (hi - lo)`` clipped to [0, 1]. Shapes ``(D,)``."""

    lo: jnp.ndarray
    hi: jnp.ndarray


def blackman_harris(n: int, sym: bool = True, dtype=None) -> jnp.ndarray:
    """4-term Blackman-Harris window of length ``n`` (as ``scipy.signal.windows.blackmanharris``).

    Args:
      n: window length (static).
      sym: symmetric window (default, scipy's default) or periodic (``sym=False``, for spectra).
    Returns:
      ``(n,)`` window.
    """
    positive("n", n)
    if n == 1:
        return jnp.ones((1,), dtype)
    m = n - 1 if sym else n
    k = jnp.arange(n, dtype=dtype or jnp.result_type(float))
    ang = 2.0 * jnp.pi * k / m
    a0, a1, a2, a3 = _BH
    return a0 - a1 * jnp.cos(ang) + a2 * jnp.cos(2 * ang) - a3 * jnp.cos(3 * ang)


def frame(x, window: int, hop: int) -> jnp.ndarray:
    """Overlapping blocks of a stream.

    Args:
      x: ``(..., T, C)`` stream, ``T >= window``.
    Returns:
      ``(..., F, window, C)`` with ``F = 1 + (T - window) // hop``; block f starts at ``f * hop``.
    """
    x = jnp.asarray(x)
    if x.ndim < 2 or x.shape[-2] < window:
        raise ValueError(f"x must have shape (..., T>={window}, C), got {tuple(x.shape)}")
    n_frames = 1 + (x.shape[-2] - window) // hop
    idx = jnp.arange(n_frames)[:, None] * hop + jnp.arange(window)[None, :]
    return jnp.take(x, idx, axis=-2)


def block_spectrum(params: SpectralParams, block) -> jnp.ndarray:
    """Max-pooled Blackman-Harris FFT magnitudes of one block (uMPC-ART Sec. 3.3 steps i-ii).

    Args:
      block: ``(..., window, C)`` wrench samples (N, Nm).
    Returns:
      ``(..., n_pooled * C)`` pooled magnitudes, ordered channel-major (all pooled bins of
      channel 0, then channel 1, ...).
    """
    block = trailing("block", block, (params.window, params.channels))
    w = blackman_harris(params.window, dtype=block.dtype)
    mag = jnp.abs(jnp.fft.rfft(block * w[:, None], axis=-2))  # (..., n_bins, C)
    pad = params.n_pooled * params.pool - params.n_bins
    # Magnitudes are >= 0, so zero padding never wins the max.
    mag = jnp.pad(mag, [(0, 0)] * (mag.ndim - 2) + [(0, pad), (0, 0)])
    mag = mag.reshape(mag.shape[:-2] + (params.n_pooled, params.pool, params.channels))
    pooled = mag.max(axis=-2)  # (..., n_pooled, C)
    return jnp.swapaxes(pooled, -1, -2).reshape(pooled.shape[:-2] + (params.n_features,))


def features(params: SpectralParams, x) -> jnp.ndarray:
    """Unscaled spectral features of a whole stream.

    Args:
      x: ``(..., T, C)`` wrench stream.
    Returns:
      ``(..., F, n_features)``, frame f covering samples ``[f*hop, f*hop + window)``.
    """
    x = trailing("x", x, (params.channels,))
    return block_spectrum(params, frame(x, params.window, params.hop))


def spectrogram(params: SpectralParams, x, bins: int | None = None) -> jnp.ndarray:
    """Magnitude spectrogram of a stream, one time-frequency map per channel (unpooled).

    Args:
      params: ``pool`` must be 1.
      x: ``(..., T, C)`` stream, ``T >= window``.
      bins: keep the lowest this many frequency bins (default all ``n_bins``).
    Returns:
      ``(..., F, bins, C)``: frame f covers samples ``[f*hop, f*hop + window)``, bin j is frequency
      ``j / (window dt)``; the same magnitudes as :func:`features`.
    """
    if params.pool != 1:
        raise ValueError(f"spectrogram needs pool=1 (unpooled bins), got pool={params.pool}")
    bins = params.n_bins if bins is None else bins
    if not 1 <= bins <= params.n_bins:
        raise ValueError(f"bins must be in [1, {params.n_bins}] for window {params.window}, got {bins}")
    f = features(params, x)                                   # (..., F, C * n_bins), channel-major
    f = f.reshape(f.shape[:-1] + (params.channels, params.n_bins))
    return jnp.swapaxes(f, -1, -2)[..., :bins, :]


def fit_minmax(X, mask=None) -> MinMax:
    """Fit a min-max scaler over all leading axes of ``X (..., D)`` (optionally masked ``(...)``)."""
    X = jnp.asarray(X)
    flat = X.reshape(-1, X.shape[-1])
    if mask is None:
        return MinMax(lo=flat.min(0), hi=flat.max(0))
    m = jnp.asarray(mask, bool).reshape(-1, 1)
    return MinMax(lo=jnp.where(m, flat, jnp.inf).min(0), hi=jnp.where(m, flat, -jnp.inf).max(0))


def minmax_scale(scaler: MinMax, x) -> jnp.ndarray:
    """Scale ``x (..., D)`` to [0, 1] (uMPC-ART Sec. 3.3 step iii).

    Out-of-range values are clipped (ART needs inputs in [0, 1]); a constant feature
    (``hi == lo``) uses span 1, as scikit-learn does, instead of dividing by zero.
    """
    x = trailing("x", x, scaler.lo.shape)
    span = scaler.hi - scaler.lo
    scaled = (x - scaler.lo) / jnp.where(span > 0, span, 1.0)
    return jnp.clip(scaled, 0.0, 1.0)


@struct.dataclass
class StreamState:
    """Ring buffer of the last ``window`` samples. ``buffer (window, C)`` oldest first,
    ``count`` samples seen (int32, saturates)."""

    buffer: jnp.ndarray
    count: jnp.ndarray


def stream_init(params: SpectralParams, dtype=jnp.float32) -> StreamState:
    return StreamState(buffer=jnp.zeros((params.window, params.channels), dtype),
                       count=jnp.zeros((), jnp.int32))


def stream_step(params: SpectralParams, state: StreamState, sample, scaler: MinMax | None = None):
    """Push one wrench sample; scan-able.

    Args:
      sample: ``(C,)`` wrench (N, Nm).
      scaler: optional fitted :class:`MinMax`; if given the feature is scaled to [0, 1].
    Returns:
      ``(state, (feature (n_features,), valid bool))``: ``valid`` is true when a full block ends
      at this sample and it is a hop boundary, i.e. exactly where :func:`features` has a frame.
    """
    sample = trailing("sample", sample, (params.channels,)).astype(state.buffer.dtype)
    buf = jnp.concatenate([state.buffer[1:], sample[None]], axis=0)
    count = jnp.minimum(state.count + 1, jnp.iinfo(jnp.int32).max)
    feat = block_spectrum(params, buf)
    if scaler is not None:
        feat = minmax_scale(scaler, feat)
    valid = (count >= params.window) & ((count - params.window) % params.hop == 0)
    return StreamState(buffer=buf, count=count), (feat, valid)


def stream_features(params: SpectralParams, x, scaler: MinMax | None = None):
    """Run :func:`stream_step` over ``x (T, C)`` with ``lax.scan``; returns ``(feat (T, D), valid (T,))``."""
    x = trailing("x", x, (params.channels,))

    def body(s, xt):
        return stream_step(params, s, xt, scaler)

    _, out = jax.lax.scan(body, stream_init(params, x.dtype), x)
    return out
