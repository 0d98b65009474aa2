"""The GIPD experiment's typed config (every key, its type and its one default).

Presets (``cmpjax/configs/gipd/*.yaml``) override a subset; ``key=value`` on the command line
overrides any; :func:`cmpjax.harness.config.parse` refuses an unknown key or a wrong type before
any stage runs. The defaults are the small CPU preset (the paper's trial counts: 20 nominal, 10
challenging per method). ``labels.make_label_params`` takes its defaults from :class:`LabelsConfig`;
the executor's fields default to ``None``: the value in ``admittance.DEFAULTS``. This module
imports no JAX, so ``--help`` and config errors come at once.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Literal, Optional

from cmpjax.harness.config import ConfigError


@dataclass(frozen=True)
class DemosConfig:
    n: int = 16                   # scripted expert demonstrations (kinesthetic stand-in)
    keep_failed: bool = False     # keep expert episodes that failed (default: successes only)


@dataclass(frozen=True)
class LabelsConfig:
    """GIPD eqs. 5-7 (the defaults of ``labels.make_label_params``)."""
    half_width: int = 10          # half-width of the axis window W_i, 50 Hz log frames (0.2 s)
    f_low: float = 0.5            # N, eq. 6
    f_high: float = 4.0           # N, eq. 6
    k_max: float = 1500.0         # N/m, along n without contact
    k_min: float = 300.0          # N/m, along n under full contact
    k_perp: float = 1500.0        # N/m, orthogonal to n
    smooth_frames: int = 10       # moving average of the stiffness labels (50 Hz frames)
    # Direction of the pre-contact frames (before a demonstration's first valid frame; reconstruction):
    # "task": the task's nominal direction n0, the mean over all demonstrations of their first stable
    # contact direction; "demo": each demonstration's own first stable contact direction.
    pre_contact: Literal["task", "demo"] = "task"
    settle_frames: Optional[int] = None   # first stable contact starts this many frames after the first valid one (None: half_width)
    stable_frames: int = 5        # frames averaged (confidence-weighted) for the first stable contact direction


@dataclass(frozen=True)
class PolicyConfig:
    obs_history: int = 2          # h_o
    horizon: int = 16             # H, policy-rate steps of each primitive
    n_basis: int = 6              # ProDMP basis functions per channel
    diffusion_steps: int = 50     # training noise levels
    ddim_steps: int = 8           # sampling steps at execution (any <= diffusion_steps)
    down_dims: tuple[int, ...] = (32, 64)   # U-Net widths
    obs_embed: int = 64
    cond_rates: bool = True       # the network sees the boundary's rates (GIPD and DP); False: observation only
    k_ref: float = 1500.0         # N/m, unit of the GIP stiffness channel (saved with the policy)
    chain_rates: Literal["pose", "all"] = "pose"        # rates the next plan's boundary inherits (trained with)
    anchor: Literal["reference", "measured"] = "reference"   # where each plan starts
    clip_stiffness: bool = False  # clip commanded stiffness into its labels' range (GIPD) / [k_low, k_high] (ACP)
    execute_steps: Optional[int] = None   # policy steps of each plan run before the next, every method; None: horizon // 2 (DP: 8 of 16)
    cond_boundary: bool = True    # GIPD and DP see their plan's boundary against the measured TCP (chain feedback)
    # GIPD's training boundaries: this share gets its chart perturbed (std: m, rad, log K, rad; the
    # default moves only K_b and n_b, so the chart is no clock), the target refitted (policy.py)
    boundary_noise: tuple[float, ...] = (0.0, 0.0, 0.5, 0.35)
    boundary_noise_prob: float = 0.5   # GIPD only; DP's share is dp.boundary_noise_prob
    loss_weights: Literal["balanced", "unit"] = "balanced"   # eq. 16: each term over its label scale, or all 1
    # GIPD's position targets of a curriculum rollout: the replayed demonstration's ("commanded"), or
    # the executed TCP orthogonal to the labelled n with the commanded component along n ("executed":
    # the compliance's slides kept, the force-making lead along n untouched; methods.orthogonal_executed)
    gip_targets: Literal["commanded", "executed"] = "commanded"
    rest_start: bool = False      # GIPD and DP: an episode's first training window starts at rest, as at inference (policy.py)

    @property
    def executed(self) -> int:
        """Policy steps each plan runs (``execute_steps``, default half the horizon)."""
        return self.horizon // 2 if self.execute_steps is None else self.execute_steps


@dataclass(frozen=True)
class TrainConfig:
    steps: int = 1500
    batch_size: int = 64
    lr: float = 1e-3
    warmup: int = 100
    ema: float = 0.995
    val_every: int = 500
    ckpt_every: int = 500


@dataclass(frozen=True)
class SelectConfig:
    """Checkpoint choice by closed-loop success on validation worlds (never the evaluation worlds)."""
    trials: int = 10              # nominal validation worlds per candidate; 0 keeps the final weights
    candidates: int = 3           # the last this many checkpoints (every train.ckpt_every steps) compete
    restarts: int = 1             # trainings per method at most (fresh init and minibatch seeds)
    accept: float = 0.5           # validation success fraction that ends the restarts


@dataclass(frozen=True)
class TimingConfig:
    """A_i / Z_i classifiers and the curriculum (GIPD Sec. III-A)."""
    steps: int = 600
    stages: int = 3               # replay (M0 labels) + autonomous stages (Nice Try, Successful)
    lead_s: float = 1.5           # admittance-required interval leading to the failure frontier [s]
    margin_frames: int = 1        # ambiguous transition frames excluded
    # Complete frames labelled from the recorded success event on (later ones excluded; 0: all to the
    # episode end); a success without a recorded event: its last completion_frames frames.
    completion_frames: int = 10
    # Admittance labels mark the contact phase (engaged frames in the progress range of the failure
    # intervals) in failing and succeeding rollouts alike; false: the interval before each failure only.
    contact_phase: bool = True
    contact_force: float = 0.5    # N, sensed force above which the tool touches the object (engagement)
    # Nice Try: a failed rollout whose progress before its failure frontier exceeds the replays' failure
    # frontier (median progress the failing direct replays reached before failing) by this much.
    nice_try_margin: float = 0.02
    z_in_rollouts: bool = True    # the frozen completion model Z also gates (terminates) the curriculum rollouts


@dataclass(frozen=True)
class ACPConfig:
    k_high: float = 1500.0        # N/m, ACP's stiff directions
    k_low: float = 200.0          # N/m, lowest predicted stiffness
    max_pos_step: float = 0.03    # m, safety filter (GIPD Sec. IV-C)
    max_rot_step: float = 0.524   # rad, safety filter
    # wrench spectrogram (GIPD Sec. IV-C: a 73 ms STFT window, 55 ms hop, 6 x 30 x 18 input at 1 kHz),
    # computed from the control-rate wrench; bins above the control rate's Nyquist do not exist
    wrench_window_s: float = 0.073
    wrench_hop_s: float = 0.055
    wrench_frames: int = 18
    wrench_bins: int = 30
    wrench_embed: int = 64        # features of the spectrogram encoder (a small CNN)


@dataclass(frozen=True)
class DPConfig:
    stiffness: float = 1500.0     # N/m, DP's fixed translational stiffness
    # network target: Diffusion Policy's is epsilon; at this preset's 1500 training steps the clean
    # sample did better on validation worlds (docs/results/gipd_fidelity.md)
    prediction: Literal["epsilon", "sample"] = "sample"
    boundary_noise_prob: float = 0.0   # DP's share of perturbed training boundaries (policy.boundary_noise's std)


@dataclass(frozen=True)
class ExecutorConfig:
    """GIPD eqs. 19-23 (``admittance.make_params``); ``None``: the value in ``admittance.DEFAULTS``."""
    v_search: Optional[float] = None   # m/s, inward search speed while support is lost
    v_max: Optional[float] = None      # m/s, progress speed at high resistance
    rho_max: Optional[float] = None    # m, correction limit


@dataclass(frozen=True)
class ImpedanceConfig:
    k_rot: float = 30.0           # Nm/rad
    damping_ratio: float = 1.0


@dataclass(frozen=True)
class CameraConfig:
    """The objects as a camera sees them (``cmpjax.sim.camera``), for every method and in every
    recorded observation; the scripted demonstrator sees the truth (as a human teacher sees the
    scene) and the robot's own state stays exact. Off: the exact object state."""
    enabled: bool = False
    rate_hz: float = 30.0         # frames per second (sample-and-hold in between)
    latency_s: float = 0.067      # image-to-use delay [s], rounded to whole frames
    pos_std: float = 0.002        # m, per-frame position noise
    rot_std: float = 0.02         # rad, per-frame orientation noise
    joint_std: float = 0.02       # rad (m for sliders), per-frame noise of the object joints (MCB's lever)
    bias_pos_std: float = 0.003   # m, per-episode calibration offset
    bias_rot_std: float = 0.03    # rad
    bias_joint_std: float = 0.02


@dataclass(frozen=True)
class EvalConfig:
    methods: tuple[str, ...] = ("gipd", "acp", "dp")
    nominal_trials: int = 20
    challenging_trials: int = 10
    plot: bool = True
    clips: bool = True            # GIFs of one success and one failure per method and condition (needs OpenGL)


@dataclass(frozen=True)
class GIPDConfig:
    task: str = "boxflip"
    seed: int = 0                         # worlds, demonstrations, curriculum and timing classifiers
    train_seed: Optional[int] = None      # network init, validation split, minibatches; None = seed
    split_seed: Optional[int] = None      # validation split of the policy trainings; None = train_seed
    backend: Literal["auto", "mujoco", "mjx"] = "auto"   # auto: mjx when JAX sees a GPU
    n_threads: int = 2                    # C-engine workers (mujoco backend)
    parallel: Literal["process", "thread"] = "process"   # mujoco workers (same results bit for bit)
    episode_s: Optional[float] = None     # episode length [s]; None = the task's own
    demos: DemosConfig = field(default_factory=DemosConfig)
    labels: LabelsConfig = field(default_factory=LabelsConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    select: SelectConfig = field(default_factory=SelectConfig)
    timing: TimingConfig = field(default_factory=TimingConfig)
    acp: ACPConfig = field(default_factory=ACPConfig)
    dp: DPConfig = field(default_factory=DPConfig)
    executor: ExecutorConfig = field(default_factory=ExecutorConfig)
    impedance: ImpedanceConfig = field(default_factory=ImpedanceConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def check(self) -> None:
        """Rules across fields and against the registries (called by ``harness.config.parse``)."""
        from cmpjax.methods import METHODS
        from cmpjax.sim.tasks import TASKS
        TASKS.get(self.task, what="task")
        for m in self.eval.methods:
            if METHODS.get(m, what="eval.methods entry").paper != "gipd":
                raise ConfigError(f"eval.methods entry {m!r} is not a GIPD-experiment method; "
                                  f"known: {', '.join(METHODS.names(paper='gipd'))}")
        for name, v, lo in (("demos.n", self.demos.n, 2), ("eval.nominal_trials", self.eval.nominal_trials, 1),
                            ("eval.challenging_trials", self.eval.challenging_trials, 1),
                            ("train.steps", self.train.steps, 1), ("policy.horizon", self.policy.horizon, 2),
                            ("policy.obs_history", self.policy.obs_history, 1), ("timing.stages", self.timing.stages, 1)):
            if v < lo:
                raise ConfigError(f"config key {name!r} must be >= {lo}, got {v}")
        s = self.select
        if s.trials < 0 or s.candidates < 1 or s.restarts < 1:
            raise ConfigError(f"select.trials must be >= 0, select.candidates and select.restarts >= 1; "
                              f"got {s.trials}, {s.candidates} and {s.restarts}")
        if s.restarts > 1 and s.trials == 0:
            raise ConfigError(f"select.restarts={s.restarts} needs select.trials > 0: restarts are judged on the "
                              "validation worlds")
        if not 0.0 <= s.accept <= 1.0:
            raise ConfigError(f"select.accept is a success fraction in [0, 1], got {s.accept}")
        if not 1 <= self.policy.executed < self.policy.horizon:
            raise ConfigError(f"policy.execute_steps must be in [1, policy.horizon - 1] = [1, {self.policy.horizon - 1}], "
                              f"got {self.policy.execute_steps}")
        if len(self.policy.boundary_noise) != 4 or min(self.policy.boundary_noise) < 0:
            raise ConfigError(f"policy.boundary_noise must be 4 standard deviations >= 0 (m, rad, log-stiffness, rad), "
                              f"got {list(self.policy.boundary_noise)}")
        for name, share in (("policy", self.policy.boundary_noise_prob), ("dp", self.dp.boundary_noise_prob)):
            if not 0.0 <= share <= 1.0:
                raise ConfigError(f"{name}.boundary_noise_prob is a share in [0, 1], got {share}")
        if self.policy.ddim_steps > self.policy.diffusion_steps:
            raise ConfigError(f"policy.ddim_steps ({self.policy.ddim_steps}) must be <= policy.diffusion_steps "
                              f"({self.policy.diffusion_steps})")


# ------------------------------------------------------------------------------------------------
# Ablation sweeps of a trained run (experiments/sweep.py, cmpjax.methods.gipd.sweep)
# ------------------------------------------------------------------------------------------------
def sweep_methods() -> tuple[str, ...]:
    """What a sweep can run: the GIPD experiment's registered methods and ``expert`` (the demonstrator)."""
    from cmpjax.methods import METHODS
    return (*METHODS.names(paper="gipd"), "expert")


@dataclass(frozen=True)
class GridConfig:
    """Swept variables (null = not swept); see :func:`cmpjax.eval.sweep.apply_cell`."""
    condition: Optional[list[str]] = None
    object_mass_scale: Optional[list[float]] = field(default_factory=lambda: [1.0, 2.0, 3.0, 5.0, 8.0])
    friction_scale: Optional[list[float]] = None
    tool_offset_y: Optional[list[float]] = None


@dataclass(frozen=True)
class SweepConfig:
    run: Optional[str] = None          # finished GIPD run folder whose policies are evaluated (null: the latest)
    grid: GridConfig = field(default_factory=GridConfig)
    methods: tuple[str, ...] = ("gipd", "acp", "dp")   # any of gipd, acp, dp, expert (the scripted demonstrator)
    seeds: tuple[int, ...] = (0, 1, 2)   # evaluation seeds (initial-state draws)
    trials: int = 10                     # trials per cell and seed
    backend: Literal["auto", "mujoco", "mjx"] = "auto"
    shard: bool = True                   # mjx: spread the worlds over all local devices
    n_threads: int = 2                   # mujoco backend workers
    parallel: Literal["process", "thread"] = "process"
    episode_s: Optional[float] = None    # None = the run's episode length

    def check(self) -> None:
        bad = [m for m in self.methods if m not in sweep_methods()]
        if bad:
            raise ConfigError(f"methods has unknown entries {bad}; known: {', '.join(sweep_methods())}")
        if self.trials < 1 or not self.seeds:
            raise ConfigError(f"need trials >= 1 and at least one seed, got trials={self.trials}, seeds={list(self.seeds)}")
        if not any(v is not None for v in asdict(self.grid).values()):
            raise ConfigError("the sweep grid is empty: give at least one variable, e.g. grid.object_mass_scale=[1,5]")
