"""The DQ-CMP experiment's typed config (every key, its type and its one default; no JAX import).

Presets (``cmpjax/configs/dq_cmp/*.yaml``) override a subset, ``key=value`` any;
:func:`cmpjax.harness.config.parse` refuses unknown keys and wrong types before any stage runs.
The defaults are the paper's where it gives them (DQ-CMP Sec. V: N = 100, K = 25, D = 10, 30 Hz
demonstration, 6 training poses, k_w in {50, 100, 200, 300, 400}) and the small CPU preset's
otherwise.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Optional

from cmpjax.harness.config import ConfigError


@dataclass(frozen=True)
class DemoConfig:
    rate_hz: float = 30.0         # kinesthetic recording rate (decimated from the control rate)


@dataclass(frozen=True)
class DMPConfig:
    """DQ-DMP (DQ-CMP eqs. 7-10); ``primitives.dq_dmp.DQDMPConfig``."""
    n_basis: int = 100
    damping: float = 10.0         # D = sqrt(4 K tau) at tau = 1, so K = D^2 / 4 = 25
    filter_omega: float = 20.0    # rad/s, forcing-free pre-filter of the 30 Hz demonstration


@dataclass(frozen=True)
class RecordConfig:
    """High-stiffness replays that record the wrench primitives (DQ-CMP Sec. IV-C, IV-D)."""
    k_w: float = 1000.0           # stiffness of the recording replays (N/m and Nm/rad)
    train_poses: int = 6          # initial poses of the GP's training set
    rate_hz: float = 100.0        # wrench samples per second used for the primitive fit


@dataclass(frozen=True)
class GPConfig:
    """GP on the start pose (DQ-CMP eqs. 12-16); hyperparameters by marginal likelihood."""
    steps: int = 300
    learning_rate: float = 0.05
    lengthscale: float = 0.1      # initial l_f (distance units of eq. 14: rad and m mixed)
    center: bool = True           # regress weights minus their training mean (zero-mean GP on the rest)


@dataclass(frozen=True)
class EvalConfig:
    methods: tuple[str, ...] = ("dq_dmp", "dq_cmp")
    k_w: tuple[float, ...] = (50.0, 100.0, 200.0, 300.0, 400.0)   # Fig. 6 stiffnesses
    poses: int = 20               # held-out start poses per method x stiffness cell
    conditions: tuple[str, ...] = ("nominal",)   # "challenging": the task's own (shoe: strong_adhesion)
    generalization_poses: int = 10   # held-out poses whose wrench is also measured stiffly (Figs. 9-10)
    damping_ratio: float = 1.0    # D_w from the task-space inertia (the paper does not give D_w)
    feed_twist: bool = True       # damp against the DMP's twist; False: eq. 18 as printed (against zero)
    plot: bool = True
    clips: bool = True            # GIFs of one success and one failure per method and condition (needs OpenGL)


@dataclass(frozen=True)
class DQCMPConfig:
    task: str = "shoe"
    seed: int = 0                 # worlds: demonstration, training and evaluation start poses
    backend: Literal["auto", "mujoco", "mjx"] = "auto"   # auto: mjx when JAX sees a GPU
    n_threads: int = 2            # C-engine workers (mujoco backend)
    parallel: Literal["process", "thread"] = "process"
    episode_s: Optional[float] = None   # episode length [s]; None = the task's own
    log_hz: float = 50.0          # rate of the saved evaluation logs
    demo: DemoConfig = field(default_factory=DemoConfig)
    dmp: DMPConfig = field(default_factory=DMPConfig)
    record: RecordConfig = field(default_factory=RecordConfig)
    gp: GPConfig = field(default_factory=GPConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    @property
    def conditions(self) -> tuple[str, ...]:
        """``eval.conditions`` with ``challenging`` read as the task's challenging condition."""
        from cmpjax.sim.tasks import TASKS
        hard = TASKS.get(self.task).challenging
        return tuple(dict.fromkeys(hard if c == "challenging" else c for c in self.eval.conditions))

    def check(self) -> None:
        """Rules across fields and against the registries (called by ``harness.config.parse``)."""
        from cmpjax.methods import METHODS
        from cmpjax.sim.tasks import TASKS
        spec = TASKS.get(self.task, what="task")
        if spec.paper != "dq_cmp":
            raise ConfigError(f"task {self.task!r} belongs to the {spec.paper} experiment; DQ-CMP tasks: "
                              f"{', '.join(TASKS.names(paper='dq_cmp'))}")
        for m in self.eval.methods:
            if METHODS.get(m, what="eval.methods entry").paper != "dq_cmp":
                raise ConfigError(f"eval.methods entry {m!r} is not a DQ-CMP-experiment method; "
                                  f"known: {', '.join(METHODS.names(paper='dq_cmp'))}")
        for c in self.eval.conditions:
            if c not in spec.conditions + ("challenging",):
                raise ConfigError(f"eval.conditions entry {c!r} is not a condition of {self.task}: {spec.conditions}")
        for name, v, lo in (("record.train_poses", self.record.train_poses, 2), ("eval.poses", self.eval.poses, 1),
                            ("eval.generalization_poses", self.eval.generalization_poses, 0),
                            ("dmp.n_basis", self.dmp.n_basis, 2), ("gp.steps", self.gp.steps, 0)):
            if v < lo:
                raise ConfigError(f"config key {name!r} must be >= {lo}, got {v}")
        for name, v in (("record.k_w", self.record.k_w), ("demo.rate_hz", self.demo.rate_hz),
                        ("record.rate_hz", self.record.rate_hz), ("log_hz", self.log_hz),
                        ("dmp.damping", self.dmp.damping), *((f"eval.k_w[{i}]", k) for i, k in enumerate(self.eval.k_w))):
            if not v > 0:
                raise ConfigError(f"config key {name!r} must be > 0, got {v}")
        if self.eval.generalization_poses > self.eval.poses:
            raise ConfigError(f"config key 'eval.generalization_poses' ({self.eval.generalization_poses}) must be <= "
                              f"eval.poses ({self.eval.poses}): the generalization study replays the first evaluation poses")
        if not self.eval.k_w:
            raise ConfigError("eval.k_w is empty: give at least one stiffness")
