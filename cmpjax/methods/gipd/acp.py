"""Adaptive Compliance Policy (ACP, Hou et al. 2024) baseline in the GIPD harness (GIPD Sec. IV-C).

ACP is a diffusion policy whose observation adds the wrench history and whose action per step is
a reference pose, a virtual target and one stiffness value. Executed with the same Cartesian
impedance controller as every method: the impedance target is the virtual target ``x_vt`` with
``K = S diag(k, k_high, k_high) S^T``, where ``S``'s first axis points from the reference pose to the
virtual target (the previous axis when they are closer than 1 mm). ACP's safety filter rejects a
chunk whose first increment exceeds ``max_pos_step`` m or ``max_rot_step`` rad and keeps the
previous command until the next query. A query's first ``execute`` steps are executed (the same
action horizon as the DP baseline).

Wrench input as GIPD Sec. IV-C adapts ACP's (7 kHz sensor -> the FR3's 1 kHz estimate): a
spectrogram of the control-rate wrench with a 73 ms window and a 55 ms hop, 18 frames (about 1 s of
history) of the lowest 30 bins per axis, percentile-normalised per axis map on the training set.
Here the control rate is 500 Hz, so a window has 36 samples and 19 bins below Nyquist: the encoder
input is ``6 x 19 x 18`` (:class:`WrenchEncoding`). Reconstruction, where the paper is silent:
log(1 + magnitude) maps with a Blackman-Harris window (:func:`cmpjax.learn.spectral.spectrogram`),
each axis map scaled so that its 1st and 99th training percentiles go to -1 and 1 (a scale of at
least 5% of the widest axis', :func:`fit_spectrogram_normalizer`), and a small CNN
(:class:`cmpjax.learn.nets.SpectrogramEncoder`) trained with the denoiser in place of ACP's ResNet.
Training windows take their wrench from the demonstrator's control-rate log
(``Episodes.wrench_ticks``), the executor keeps the same samples in a ring buffer. Labels follow
ACP's approximate-compliance rule: ``k`` falls from ``k_high`` to ``k_low`` as the demonstrated
force rises (GIPD eq. 6's ramp), and ``x_vt = x_ref - f / k`` so that the spring reproduces the
demonstrated force ``f`` at the reference pose. The policy runs inside the executor at each
replanning tick (it needs the control-side wrench); GIPD and DP never see the wrench.

Action layout ``(H, 10)``: ``[p - p_b, 2 Log(q q_b^-1), x_vt - p, log k]`` relative to the last
command ``(p_b, q_b)``.
"""
from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from cmpjax.control import impedance
from cmpjax.geometry import quaternion as quat
from cmpjax.eval import metrics as emetrics
from cmpjax.io import checkpoints
from cmpjax.learn import diffusion, nets, spectral
from cmpjax.learn import train as tr
from cmpjax.methods.gipd import data as gdata
from cmpjax.methods.gipd.execution import check_execute, push_history
from cmpjax.sim.rollout import ParamFn

ACT_DIM = 10
PERCENTILES = (1.0, 99.0)     # of each axis map over the training windows -> [-1, 1]
MIN_SCALE = 0.05              # an axis map's scale is at least this share of the widest axis'


@struct.dataclass
class WrenchEncoding:
    """Static spectrogram layout of ACP's wrench input, in control ticks: ``window`` samples per
    STFT frame, ``hop`` between frames, ``frames`` frames, the lowest ``bins`` bins."""

    window: int = struct.field(pytree_node=False)
    hop: int = struct.field(pytree_node=False)
    frames: int = struct.field(pytree_node=False)
    bins: int = struct.field(pytree_node=False)

    @property
    def buffer(self) -> int:
        """Control-rate wrench samples the spectrogram covers."""
        return self.window + (self.frames - 1) * self.hop

    @property
    def params(self) -> spectral.SpectralParams:
        return spectral.SpectralParams(window=self.window, hop=self.hop, pool=1, channels=6)


def wrench_encoding(c, control_dt: float) -> WrenchEncoding:
    """The :class:`WrenchEncoding` of an ``ACPConfig`` at control period ``control_dt`` s (bins
    capped at the window's ``window // 2 + 1``)."""
    window = max(2, int(round(c.wrench_window_s / control_dt)))
    hop = max(1, int(round(c.wrench_hop_s / control_dt)))
    if c.wrench_frames < 1 or c.wrench_bins < 1:
        raise ValueError(f"acp.wrench_frames and acp.wrench_bins must be >= 1, got {c.wrench_frames}, {c.wrench_bins}")
    return WrenchEncoding(window=window, hop=hop, frames=int(c.wrench_frames),
                          bins=min(int(c.wrench_bins), window // 2 + 1))


@struct.dataclass
class ACPModel:
    """Trained ACP: network ``variables``, normalisers and static sizes."""

    variables: dict
    obs_norm: gdata.Normalizer
    act_norm: gdata.Normalizer
    spec_norm: gdata.Normalizer
    enc: WrenchEncoding
    h_o: int = struct.field(pytree_node=False)
    horizon: int = struct.field(pytree_node=False)
    diffusion_steps: int = struct.field(pytree_node=False)
    sample_steps: int = struct.field(pytree_node=False)
    down_dims: tuple = struct.field(pytree_node=False)
    wrench_embed: int = struct.field(pytree_node=False, default=64)


class ACPNetwork(nn.Module):
    """ACP's denoiser: the wrench spectrogram encoded by a CNN, concatenated with the flat observation
    history, conditions a 1-D U-Net over the action chunk. ``encode(obs, spec) -> cond`` once per query,
    ``denoise(z, k, cond)`` per sampling step; ``__call__`` is both (training)."""

    down_dims: tuple
    wrench_embed: int

    def setup(self):
        self.wrench = nets.SpectrogramEncoder(self.wrench_embed)
        self.unet = nets.ConditionalUnet1D(head=nets.TrajectoryHead(ACT_DIM), down_dims=tuple(self.down_dims))

    def encode(self, obs, spec):
        return jnp.concatenate([obs, self.wrench(spec)], -1)

    def denoise(self, z, k, cond):
        return self.unet(z, k, cond)

    def __call__(self, z, k, obs, spec):
        return self.denoise(z, k, self.encode(obs, spec))


def network(model: ACPModel) -> ACPNetwork:
    return ACPNetwork(down_dims=tuple(model.down_dims), wrench_embed=model.wrench_embed)


def log_spectrogram(enc: WrenchEncoding, buf):
    """``log(1 + |STFT|)`` maps of a control-rate wrench buffer ``(..., enc.buffer, 6)`` oldest
    first -> ``(..., frames, bins, 6)``."""
    return jnp.log1p(spectral.spectrogram(enc.params, buf, enc.bins))


def fit_spectrogram_normalizer(spec) -> gdata.Normalizer:
    """Per-axis scaling of training maps ``(M, frames, bins, 6)``: the 1st and 99th percentiles of
    each axis map go to -1 and 1, with each axis' half-range at least ``MIN_SCALE`` of the widest
    axis'. Without that floor an axis that is nearly silent in the demonstrations (the tool's
    torques: 1e-4 N m at the 99th percentile on BoxFlip) would scale its noise by 1e3, and a
    condition that moves it (the heavy box: 7e-3 N m) would reach the network as inputs near 100."""
    lo, hi = np.percentile(np.asarray(spec, np.float64), PERCENTILES, axis=(0, 1, 2))
    half = (hi - lo) / 2
    half = np.maximum(half, max(MIN_SCALE * half.max(), 1e-3))
    return gdata.Normalizer(mean=jnp.asarray((lo + hi) / 2, jnp.float32), std=jnp.asarray(half, jnp.float32))


def _inputs(model: ACPModel, hist, spec):
    """Network inputs: the flat normalised observation history and the normalised maps."""
    o = model.obs_norm.normalize(hist)
    return o.reshape(o.shape[:-2] + (-1,)), model.spec_norm.normalize(spec)


def training_buffer(stream, tick: int, length: int):
    """The ``length`` control-rate samples up to and including ``tick`` of one episode's wrench
    ``stream (ticks, 6)`` (tick 0 first), oldest first; before tick 0 the first sample repeats (the
    executor's buffer starts filled with its first wrench)."""
    idx = np.clip(np.arange(tick - length + 1, tick + 1), 0, None)
    return stream[idx]


def labels_from_demo(p, f, k_high, k_low, f_low, f_high):
    """Per-frame ACP targets: reference pose, virtual target ``p - f/k`` and stiffness ``k``."""
    fn = np.linalg.norm(f, axis=-1)
    a = np.clip((fn - f_low) / (f_high - f_low), 0.0, 1.0)
    k = (1 - a) * k_high + a * k_low
    vt = p - f / k[..., None]
    return vt, k


def actions(p, q, vt, k, pb, qb):
    """Action chunk ``(H, 10)`` relative to the boundary command ``(pb, qb)``."""
    r = np.asarray(quat.log_at(jnp.asarray(qb)[None], jnp.asarray(q)))
    return np.concatenate([p - pb, r, vt - p, np.log(k)[:, None]], -1)


def train_on_demos(ctx, demos, train_cfg: tr.TrainConfig, tag: str = "acp") -> dict:
    """Build the ACP dataset from the initial demonstrations, train, save ``policy_<tag>``
    (checkpoints in ``ckpt_<tag>``; init key ``init-<tag>``)."""
    cfg = ctx.cfg
    c = cfg.acp
    H, h_o = int(cfg.policy.horizon), int(cfg.policy.obs_history)
    s = demos.stride
    enc = wrench_encoding(c, ctx.task.control_dt)
    stream, per_entry = demos.control_rate_wrench()
    hist_l, buf_l, act_l, ep_l = [], [], [], []
    for e in range(demos.n):
        p, q, f, obs = demos.tcp_pos[e], demos.tcp_quat[e], demos.wrench[e, :, :3], demos.obs[e]
        vt, k = labels_from_demo(p, f, c.k_high, c.k_low, cfg.labels.f_low, cfg.labels.f_high)
        T = p.shape[0]
        pad = lambda x: np.concatenate([x, np.repeat(x[-1:], H * s, 0)], 0)
        P, Q, VT, Kk = pad(p), pad(q), pad(vt), pad(k)
        for t in range(0, T, s):
            idx = t + np.arange(H) * s
            hist_l.append(np.stack([obs[max(0, t - j * s)] for j in reversed(range(h_o))]))
            buf_l.append(training_buffer(stream[e], t * per_entry, enc.buffer))
            act_l.append(actions(P[idx], Q[idx], VT[idx], Kk[idx], p[t], q[t]))
            ep_l.append(e)
    hist = np.stack(hist_l).astype(np.float32)
    spec = np.asarray(jax.jit(functools.partial(log_spectrogram, enc))(np.stack(buf_l).astype(np.float32)))
    act, ep = np.stack(act_l).astype(np.float32), np.asarray(ep_l)
    val_ep = np.isin(ep, np.nonzero(emetrics.episode_split(demos.n, gdata.VAL_FRACTION, ctx.split_seed))[0])
    tr_i = ~val_ep
    model = ACPModel(variables={}, obs_norm=gdata.fit_normalizer(hist[tr_i], 1),
                     act_norm=gdata.fit_normalizer(act[tr_i], 1), spec_norm=fit_spectrogram_normalizer(spec[tr_i]),
                     enc=enc, h_o=h_o, horizon=H, diffusion_steps=int(cfg.policy.diffusion_steps),
                     sample_steps=int(cfg.policy.ddim_steps),
                     down_dims=tuple(int(d) for d in cfg.policy.down_dims), wrench_embed=int(c.wrench_embed))
    sched = diffusion.cosine_schedule(model.diffusion_steps)
    net = network(model)
    data = {"hist": hist, "spec": spec, "act": act}

    def loss_fn(variables, batch, key):
        z0 = model.act_norm.normalize(batch["act"])
        kk, ke = jax.random.split(key)
        k = jax.random.randint(kk, z0.shape[:1], 0, sched.num_steps)
        zk = diffusion.q_sample(sched, z0, k, jax.random.normal(ke, z0.shape))
        pred = net.apply(variables, zk, k, *_inputs(model, batch["hist"], batch["spec"]))
        mse = jnp.mean((pred - z0) ** 2)
        return mse, {"mse": mse}

    variables = nets.init_params(net, ctx.key_for("init-" + tag, train=True), jnp.zeros((1, H, ACT_DIM)),
                                 jnp.zeros(1, jnp.int32), *_inputs(model, jnp.asarray(hist[:1]), jnp.asarray(spec[:1])))
    ctx.log(f"  [train {tag}] {int(tr_i.sum())} train / {int(val_ep.sum())} val windows")
    take = lambda m: {k: v[m] for k, v in data.items()}
    state, hist_tr = tr.train(loss_fn, variables, take(tr_i), train_cfg, val_data=take(val_ep) if val_ep.any() else None,
                              ckpt_dir=ctx.path(f"ckpt_{tag}"), log=lambda m: ctx.log(f"  [train {tag}] {m}"))
    model = model.replace(variables=state.ema_params)
    save(ctx.path(f"policy_{tag}"), model)
    return {"windows": int(len(act)), "final_val": hist_tr["val"][-1] if hist_tr["val"] else None}


def save(path, model: ACPModel) -> None:
    meta = {"h_o": model.h_o, "horizon": model.horizon, "diffusion_steps": model.diffusion_steps,
            "sample_steps": model.sample_steps, "down_dims": list(model.down_dims),
            "wrench_embed": model.wrench_embed,
            "wrench_encoding": [model.enc.window, model.enc.hop, model.enc.frames, model.enc.bins]}
    tree = {"variables": model.variables, "obs_mean": model.obs_norm.mean, "obs_std": model.obs_norm.std,
            "act_mean": model.act_norm.mean, "act_std": model.act_norm.std, "spec_mean": model.spec_norm.mean,
            "spec_std": model.spec_norm.std}
    checkpoints.save(path, tree, meta)


def load(path) -> ACPModel:
    raw, meta = checkpoints.restore(path)
    if "wrench_encoding" not in meta:
        raise ValueError(f"{path}: an ACP policy saved before the wrench spectrogram (50 Hz STFT features); "
                         "retrain it (its network's inputs differ)")
    f = lambda x: jnp.asarray(x, jnp.float32)
    window, hop, frames, bins = (int(v) for v in meta["wrench_encoding"])
    variables = jax.tree_util.tree_map(f, raw["variables"])
    return ACPModel(variables=variables, obs_norm=gdata.Normalizer(f(raw["obs_mean"]), f(raw["obs_std"])),
                    act_norm=gdata.Normalizer(f(raw["act_mean"]), f(raw["act_std"])),
                    spec_norm=gdata.Normalizer(f(raw["spec_mean"]), f(raw["spec_std"])),
                    enc=WrenchEncoding(window=window, hop=hop, frames=frames, bins=bins), h_o=int(meta["h_o"]),
                    horizon=int(meta["horizon"]), diffusion_steps=int(meta["diffusion_steps"]),
                    sample_steps=int(meta["sample_steps"]), down_dims=tuple(meta["down_dims"]),
                    wrench_embed=int(meta["wrench_embed"]))


def push_wrench(buf, tick, wrench):
    """The ring buffer ``buf (L, 6)`` with control tick ``tick``'s wrench written at row ``tick % L``
    (one row per tick: the executor calls this every control tick)."""
    return buf.at[tick % buf.shape[0]].set(wrench)


def ordered_buffer(buf, tick):
    """The ring buffer ``buf (L, 6)`` oldest first, ending at the tick ``tick`` just written; the
    rows before the episode's first tick hold that first sample (row 0 while ``tick < L``), as
    :func:`training_buffer` pads. Called at replanning only."""
    L = buf.shape[0]
    ordered = jnp.roll(buf, -(tick % L + 1), axis=0)
    before_start = tick - L + 1 + jnp.arange(L) < 0
    return jnp.where(before_start[:, None], buf[0], ordered)


@struct.dataclass
class ACPState:
    """Executor state: tick counter, obs history, wrench ring buffer ``buf (enc.buffer, 6)`` at the
    control rate (tick ``i`` at row ``i % enc.buffer``), the executed part of the current
    chunk (``execute + 1`` samples of reference position ``p``, orientation ``q``, virtual target
    ``vt`` and stiffness ``k``) and the segment ``seg`` of it being executed, compliance axis."""

    tick: jnp.ndarray
    frame: jnp.ndarray
    hist: jnp.ndarray
    buf: jnp.ndarray
    p: jnp.ndarray
    q: jnp.ndarray
    vt: jnp.ndarray
    k: jnp.ndarray
    seg: jnp.ndarray
    axis: jnp.ndarray
    started: jnp.ndarray
    rejected: jnp.ndarray


def make_executor(model: ACPModel, c, k_rot: float, task, clip_stiffness: bool = False, execute: int = 1):
    """``(init, executor_fn)``: the ACP policy queried every ``execute`` policy steps inside the
    control loop (``c``: the experiment's ``ACPConfig``); each query's first ``execute`` segments
    are executed, linearly interpolated, as the DP baseline's.
    ``executor_fn`` is a :class:`ParamFn` bound to ``model``: other checkpoints reuse the compile.
    ``clip_stiffness`` clips the predicted ``k`` into its labels' range ``[k_low, k_high]``."""
    execute = check_execute(execute, model.horizon)
    obs_dim = int(model.obs_norm.mean.shape[-1])
    k_high = float(c.k_high)

    def init():
        n = execute + 1
        return ACPState(tick=jnp.asarray(0, jnp.int32), frame=jnp.asarray(0, jnp.int32),
                        hist=jnp.zeros((model.h_o, obs_dim)), buf=jnp.zeros((model.enc.buffer, 6)), p=jnp.zeros((n, 3)),
                        q=jnp.broadcast_to(jnp.array([1.0, 0, 0, 0]), (n, 4)), vt=jnp.zeros((n, 3)),
                        k=jnp.full((n,), k_high), seg=jnp.asarray(0, jnp.int32),
                        axis=jnp.array([0.0, 0.0, 1.0]), started=jnp.asarray(False), rejected=jnp.asarray(0, jnp.int32))

    k_range = (float(c.k_low), k_high) if clip_stiffness else None
    step = _executor_step(task, float(k_rot), k_high, float(c.max_pos_step), float(c.max_rot_step), k_range, execute)
    return init, ParamFn(step, model)


@functools.lru_cache(maxsize=64)
def _executor_step(task, k_rot, k_high, max_pos_step, max_rot_step, k_range, execute):
    K_rot = k_rot * jnp.eye(3)

    def replan(model: ACPModel, s: ACPState, obs, key):
        o = task.observe(obs)
        hist = push_history(s.frame, s.hist, o)
        j = s.frame % execute
        pb = jnp.where(s.started, s.p[-1], obs.robot.tcp_pos)
        qb = jnp.where(s.started, s.q[-1], obs.robot.tcp_quat)
        net = network(model)
        cond = net.apply(model.variables, *_inputs(model, hist, log_spectrogram(model.enc, ordered_buffer(s.buf, s.tick))),
                         method=ACPNetwork.encode)

        def x0_fn(z, k):
            return net.apply(model.variables, z, k, cond, method=ACPNetwork.denoise)

        z = diffusion.sample(x0_fn, diffusion.cosine_schedule(model.diffusion_steps),
                             jax.random.normal(key, (model.horizon, ACT_DIM)),
                             jax.random.fold_in(key, 1), steps=model.sample_steps)
        a = model.act_norm.denormalize(z)[:execute + 1]
        p = pb + a[:, :3]
        q = quat.exp_at(qb, a[:, 3:6])
        vt = p + a[:, 6:9]
        k = jnp.exp(a[:, 9])
        k = k if k_range is None else jnp.clip(k, *k_range)
        dp = jnp.linalg.norm(p[1] - pb)
        dr = quat.distance(q[1], qb)
        ok = (dp <= max_pos_step) & (dr <= max_rot_step) & jnp.all(jnp.isfinite(a))
        ok = ok | ~s.started
        fresh = j == 0
        # a rejected chunk holds the previous command (every segment collapses onto its end point)
        keep = lambda new, old: jnp.where(fresh, jnp.where(ok, new, jnp.broadcast_to(old[-1], old.shape)), old)
        return s.replace(frame=s.frame + 1, hist=hist, p=keep(p, s.p), q=keep(q, s.q), vt=keep(vt, s.vt),
                         k=keep(k, s.k), seg=j, started=jnp.asarray(True),
                         rejected=s.rejected + (fresh & ~ok).astype(jnp.int32))

    def executor_fn(model: ACPModel, s: ACPState, plan, obs, wrench, t_plan, key):
        del plan
        s = s.replace(buf=push_wrench(s.buf, s.tick, wrench))
        s = jax.lax.cond(t_plan == 0.0, lambda st: replan(model, st, obs, key), lambda st: st, s)
        w = jnp.clip(t_plan / task.policy_dt, 0.0, 1.0)
        lerp = lambda x: x[s.seg] + w * (x[s.seg + 1] - x[s.seg])
        p, vt, k = lerp(s.p), lerp(s.vt), lerp(s.k)
        q = quat.slerp(s.q[s.seg], s.q[s.seg + 1], w)
        d = vt - p
        dn = jnp.linalg.norm(d)
        axis = jnp.where(dn > 1e-3, d / jnp.maximum(dn, 1e-9), s.axis)
        K = k_high * jnp.eye(3) + (k - k_high) * jnp.outer(axis, axis)
        ref = impedance.impedance_ref(vt, q, K, K_rot)
        aux = dict(gate=jnp.zeros(()), rho=dn, f_c=jnp.zeros(()), n=axis, A=jnp.zeros(()), Z=jnp.zeros(()), p0=p)
        return s.replace(tick=s.tick + 1, axis=axis), ref, aux

    return executor_fn
