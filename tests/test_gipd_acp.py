"""The ACP baseline's wrench input (GIPD Sec. IV-C): the control-rate spectrogram, and that the
executor's ring buffer hands the network the same samples a training window was cut from."""
import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.signal import windows

from cmpjax.learn import nets, spectral
from cmpjax.methods.gipd import acp
from cmpjax.methods.gipd.config import ACPConfig
from cmpjax.methods.gipd.episodes import Episodes


def test_spectrogram_matches_numpy_stft():
    """Each frame's magnitudes equal |rfft| of the Blackman-Harris-windowed block (scipy's window)."""
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2, 100, 3)).astype(np.float32)
    p = spectral.SpectralParams(window=16, hop=7, pool=1, channels=3)
    got = np.asarray(spectral.spectrogram(p, x, bins=6))
    w = windows.blackmanharris(16, sym=True)
    n_frames = 1 + (100 - 16) // 7
    assert got.shape == (2, n_frames, 6, 3)
    for f in (0, 5, n_frames - 1):
        block = x[:, f * 7:f * 7 + 16].astype(np.float64) * w[None, :, None]
        np.testing.assert_allclose(got[:, f], np.abs(np.fft.rfft(block, axis=1))[:, :6], rtol=1e-4, atol=1e-4)
    with pytest.raises(ValueError, match="pool=1"):
        spectral.spectrogram(spectral.SpectralParams(window=16, hop=7, pool=2, channels=3), x)
    with pytest.raises(ValueError, match="bins"):
        spectral.spectrogram(p, x, bins=10)


def test_encoding_at_500_hz_is_the_papers_window_and_hop():
    """73 ms / 55 ms at 500 Hz: 36-sample windows every 28 samples, 18 frames over 512 samples
    (about 1 s), the 19 bins below Nyquist (the paper's 30 need its 1 kHz)."""
    enc = acp.wrench_encoding(ACPConfig(), 0.002)
    assert (enc.window, enc.hop, enc.frames, enc.bins, enc.buffer) == (36, 28, 18, 19, 512)
    spec = acp.log_spectrogram(enc, jnp.zeros((enc.buffer, 6)))
    assert spec.shape == (18, 19, 6)
    assert acp.wrench_encoding(ACPConfig(), 0.001).bins == 30


@pytest.mark.parametrize("tick", [0, 3, 27, 511, 512, 1300])
def test_executor_buffer_equals_the_training_window(tick):
    """The ring buffer (zeros at the start) after ``tick + 1`` pushes, read oldest first, is
    ``training_buffer`` of the same stream at that tick (before tick 0: the first sample repeated)."""
    L = 64
    stream = np.random.default_rng(1).normal(size=(tick + 1, 6)).astype(np.float32)
    buf = jnp.zeros((L, 6))
    push = jax.jit(acp.push_wrench)
    for i in range(tick + 1):
        buf = push(buf, jnp.asarray(i), jnp.asarray(stream[i]))
    np.testing.assert_array_equal(np.asarray(acp.ordered_buffer(buf, jnp.asarray(tick))),
                                  acp.training_buffer(stream, tick, L))


def test_control_rate_wrench_unrolls_the_logged_ticks():
    """``wrench_ticks`` as the demonstrator logs it (the last k ticks at each entry, zeros before the
    episode) unrolls to the stream from tick 0, whose every k-th sample is the logged entry."""
    k, T = 10, 5
    stream = np.random.default_rng(2).normal(size=(2, (T - 1) * k + 1, 6)).astype(np.float32)
    padded = np.concatenate([np.zeros((2, k - 1, 6), np.float32), stream], 1)
    ticks = np.stack([padded[:, t * k:t * k + k] for t in range(T)], 1)     # entry t ends at tick t k
    z = np.zeros((2, T))
    eps = Episodes(tcp_pos=z, tcp_quat=z, tcp_vel=z, ref_pos=z, ref_quat=z, ref_K=z, wrench=stream[:, ::k],
                   obs=z, events=z, progress=z, success=z[:, 0], failed=z[:, 0], reason=z[:, 0], gate=z, rho=z,
                   A=z, Z=z, log_dt=0.02, stride=5, wrench_ticks=ticks)
    got, per = eps.control_rate_wrench()
    assert per == k
    np.testing.assert_array_equal(got, stream)
    with pytest.raises(ValueError, match="rerun the demos stage"):
        dataclasses.replace(eps, wrench_ticks=None).control_rate_wrench()


def test_spectrogram_normalizer_maps_percentiles_to_unit():
    rng = np.random.default_rng(3)
    spec = rng.gamma(2.0, size=(50, 4, 5, 6)) * np.arange(1, 7)
    norm = acp.fit_spectrogram_normalizer(spec)
    z = np.asarray(norm.normalize(jnp.asarray(spec, jnp.float32)))
    for c in range(6):
        np.testing.assert_allclose(np.percentile(z[..., c], [1, 99]), [-1, 1], atol=1e-4)


def test_spectrogram_normalizer_does_not_amplify_a_silent_axis():
    """An axis near zero in training (a point finger's torques) is scaled like the widest axis'
    5%, so a small signal there stays a small input instead of growing by the inverse of its noise."""
    rng = np.random.default_rng(4)
    spec = rng.gamma(2.0, size=(50, 4, 5, 6))
    spec[..., 3] = 1e-5 * rng.random((50, 4, 5))                       # silent in training
    norm = acp.fit_spectrogram_normalizer(spec)
    widest = (np.percentile(spec[..., 0], 99) - np.percentile(spec[..., 0], 1)) / 2
    np.testing.assert_allclose(float(norm.std[3]), acp.MIN_SCALE * widest, rtol=0.2)
    assert abs(float(norm.normalize(jnp.full((6,), 0.01))[3])) < 1.0      # ~10 with a 1e-3 floor


def test_spectrogram_encoder_shapes_and_batch_independence():
    enc = nets.SpectrogramEncoder(out_dim=8)
    x = jax.random.normal(jax.random.PRNGKey(0), (3, 18, 19, 6))
    v = enc.init(jax.random.PRNGKey(1), x)
    y = enc.apply(v, x)
    assert y.shape == (3, 8)
    np.testing.assert_allclose(enc.apply(v, x[1]), y[1], rtol=1e-5, atol=1e-5)   # unbatched input
    with pytest.raises(ValueError, match="frames, bins, C"):
        enc.apply(v, x[0, 0])
