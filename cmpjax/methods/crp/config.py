"""The CRP experiments' typed config (every key, its type and its one default; no JAX import).

One schema serves both experiments (``task``: ``grasp`` for ``experiments/crp_grasp.py``, ``bottle``
for ``experiments/crp_bottle.py``). Model and training defaults are the small CPU preset's; the
paper's own (CRP Table 2: feature 64, width 128, 4 layers, 4 heads, AdamW 1e-4, batch 32, 300
epochs, KL 1e-5 annealed over 100 epochs, current weight 0.1) are the ``full`` presets'.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from cmpjax.harness.config import ConfigError


@dataclass(frozen=True)
class OperatorConfig:
    """The scripted teleoperator (``crp.teleop``); ranges ``(lo, hi)`` are drawn per episode [s]."""
    close_start: tuple[float, float] = (0.3, 0.7)
    close_time: tuple[float, float] = (1.2, 2.0)
    lift_start: tuple[float, float] = (2.6, 3.2)
    lift_time: float = 0.8
    lift_height: float = 0.06           # m
    finger_spread: float = 0.1          # per-finger closure factor in 1 +- this
    force_spread: float = 0.1           # log-normal std of the person's force target
    delay_ticks: tuple[int, int] = (1, 3)
    contact: float = 0.15               # a felt force above this fraction of the target: in contact
    gain: float = 1.0                   # 1/s closure rate per unit relative force error, in contact
    max_rate: float = 0.5               # 1/s the fastest regulating closure change
    safety: float = 1.0                 # hold-force multiple (the geometric mean with the crush force is the margin)
    margin_n: float = 0.2               # N added to the hold force
    tremor: float = 0.005               # rad, std of the command's tremor


@dataclass(frozen=True)
class SensorConfig:
    """What the motor drivers add to the reported currents (``current_model.SensorParams``, CRP eq. 24)
    and the torque noise of eq. 20."""
    noise_std: float = 0.003            # Nm
    quant_step: float = 0.00269         # A (a Dynamixel XC330's resolution)
    spike_prob: float = 0.002           # per joint and frame
    spike_amp: float = 0.2              # A


@dataclass(frozen=True)
class ModelConfig:
    """The ACT-style predictor (``learn.act.ACTConfig``); H and K are the paper's 10 frames."""
    H: int = 10
    K: int = 10
    feat_dim: int = 32
    d_model: int = 64
    n_layers: int = 2
    n_heads: int = 4
    latent_dim: int = 16
    enc_layers: int = 1
    conv_channels: int = 32
    current_hidden: int = 32
    dropout: float = 0.1


@dataclass(frozen=True)
class TrainConfig:
    """CRP Sec. A.4 (eqs. 13-17); the preset's epochs and annealing are shortened alike."""
    learning_rate: float = 3e-4
    weight_decay: float = 1e-4
    batch_size: int = 64
    epochs: int = 30
    kl_max: float = 1e-5
    anneal_epochs: int = 10
    current_weight: float = 0.1
    val_fraction: float = 0.2           # the paper's 80/20 split, by demonstration
    small_motion: float = 0.02          # rad, eq. 7's eps_move for the bottle's policy data (0: off);
                                        # the paper filters policy datasets, not teleoperation ones


@dataclass(frozen=True)
class DemoConfig:
    """Demonstrations (CRP Table 1: 50 per object and 50 free-space motions; 100 bottle holdings)."""
    per_object: int = 6
    free_space: int = 6
    bottle: int = 60


@dataclass(frozen=True)
class EvalConfig:
    """Closed-loop evaluation: ``trials`` per object (grasp) or per cell (bottle).

    ``M``: the aggregation windows of Table 3 (bottle; grasping uses ``M_default``).
    ``kl_values``: the KL weights of Tables 4-5, one training each (``train.kl_max`` is CRP's own).
    """
    methods: tuple[str, ...] = ("crp", "crp_position_only", "fixed_closure")
    trials: int = 10
    M: tuple[int, ...] = (1, 2, 3, 4)
    M_default: int = 3
    alpha: float = 0.5
    kl_values: tuple[float, ...] = (0.0, 1e-6, 1e-5, 1e-4)
    fist_trials: int = 10
    lifted_m: float = 0.03              # an object this far above its start counts as lifted
    fist_tolerance: float = 0.2         # rad: every flexion joint this close to the intent's fist
    plot: bool = True


@dataclass(frozen=True)
class CRPConfig:
    task: Literal["grasp", "bottle"] = "grasp"
    mount: Literal["wrist", "fr3"] = "wrist"     # the hand on a lifting wrist (fast) or under an FR3's flange
    seed: int = 0
    n_threads: int = 2
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    demos: DemoConfig = field(default_factory=DemoConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def check(self) -> None:
        from cmpjax.methods import METHODS
        for m in self.eval.methods:
            if METHODS.get(m, what="eval.methods entry").paper != "crp":
                raise ConfigError(f"eval.methods entry {m!r} is not a CRP-experiment method; "
                                  f"known: {', '.join(METHODS.names(paper='crp'))}")
        if any(int(m) < 1 for m in (*self.eval.M, self.eval.M_default)):
            raise ConfigError(f"eval.M and eval.M_default need M >= 1 (aggregated chunks, CRP eq. 18), "
                              f"got {self.eval.M} and {self.eval.M_default}")
        if max(*self.eval.M, self.eval.M_default) > self.model.K:
            raise ConfigError(f"eval.M cannot exceed model.K={self.model.K} (older chunks have no entry for now)")
        if any(k < 0 for k in (*self.eval.kl_values, self.train.kl_max)):
            raise ConfigError("KL weights (eval.kl_values, train.kl_max) must be >= 0")
        if self.train.small_motion < 0:
            raise ConfigError(f"train.small_motion must be >= 0 (rad), got {self.train.small_motion}")
        if not 0.0 < self.train.val_fraction < 1.0:
            raise ConfigError(f"train.val_fraction must be in (0, 1), got {self.train.val_fraction}")
        for name, v in (("demos.per_object", self.demos.per_object), ("demos.bottle", self.demos.bottle),
                        ("eval.trials", self.eval.trials), ("train.epochs", self.train.epochs),
                        ("train.batch_size", self.train.batch_size)):
            if v < 1:
                raise ConfigError(f"config key {name!r} must be >= 1, got {v}")
        if self.demos.per_object < 2 or self.demos.bottle < 2:
            raise ConfigError("at least 2 demonstrations per object and bottle are needed for the 80/20 split")
        if self.model.d_model % self.model.n_heads:
            raise ConfigError(f"model.d_model={self.model.d_model} must be divisible by model.n_heads={self.model.n_heads}")
        s = self.sensor
        if min(s.noise_std, s.quant_step, s.spike_amp) < 0 or not 0.0 <= s.spike_prob <= 1.0:
            raise ConfigError(f"sensor: noise_std, quant_step, spike_amp must be >= 0 and spike_prob in [0, 1], got {s}")
        if not self.eval.alpha > 0:
            raise ConfigError(f"eval.alpha must be > 0, got {self.eval.alpha}")
