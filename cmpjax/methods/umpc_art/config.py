"""The uMPC-ART assembly experiment's typed config (every key, its type and its one default; no
JAX import). The paper gives the structure (Secs. 3-4) but few numbers: the exploration
frequencies (2.7, 5.4, 4.5 Hz, Fig. 4) and the MPC at 200 Hz; the rest are reconstructions,
named in :mod:`cmpjax.methods.umpc_art.closed_loop` and the modules it composes.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from cmpjax.harness.config import ConfigError


@dataclass(frozen=True)
class DemoConfig:
    n_basis: int = 20             # RBFs of each stage wDMP (eqs. 1-9)
    duration_s: float = 4.0       # the scripted demonstration's length


@dataclass(frozen=True)
class PolicyConfig:
    """The stage policy (Algorithm 2) and its jiggling (eqs. 10-12)."""
    explore_s: float = 1.5
    detect_s: float = 1.5
    n_confirm: int = 250          # consecutive control ticks (0.5 s) with an aligned label
    retreat_m: float = 0.01
    retreat_s: float = 0.5
    explore_amplitude: tuple[float, float, float] = (6.0, 6.0, 4.0)   # N
    explore_frequency: tuple[float, float, float] = (2.7, 5.4, 4.5)   # Hz (Fig. 4)
    explore_delta: float = 0.5
    explore_press_n: float = 5.0  # N along n_d while exploring (policy.Params.explore_press)
    detect_f_max: float = 10.0    # N, the alignment check's push along n_d


@dataclass(frozen=True)
class MPCConfig:
    """The AMPC (eq. 16): horizon steps of ``dt`` s, one solve every ``every`` control ticks."""
    horizon: int = 5
    dt: float = 0.004
    every: int = 2                # 250 Hz on the 500 Hz scene (the paper: 200 Hz)
    iterations: int = 2           # iLQR iterations per solve (warm-started)
    w_task_lin: float = 2.0e4     # task-space tracking weights (ampc.Params.w_task)
    w_task_ang: float = 200.0
    w_q: float = 1.0              # postural joint weight
    w_qd: float = 1.0
    w_u: float = 1.0e-3
    reach: float = 0.003          # m, see closed_loop.Skill.reach
    lateral_compliance: float = 5.0e-4   # m/N across the assembly axis (closed_loop.Skill.lateral_compliance)


@dataclass(frozen=True)
class ComplianceConfig:
    """Eqs. 23-25 and the baselines' stiffness."""
    k_lin: tuple[float, float] = (100.0, 1500.0)   # N/m (min, max)
    k_ang: tuple[float, float] = (10.0, 150.0)     # Nm/rad
    alpha_k: float = -20.0
    c_k: float = 0.5
    f_retract: tuple[float, float] = (-3.0, 0.0)   # N (min, max) of eq. 25: less than the exploration's push
    uncertainty_tau: float = 0.05  # s, low-pass of the log-likelihood S is read from
    cic_k_lin: float = 1000.0     # CIC's fixed isotropic stiffness
    cic_k_ang: float = 60.0
    mpvic_error_m: float = 0.002  # MPVIC: translation error at which its stiffness is halfway up


@dataclass(frozen=True)
class AssistConfig:
    """Assistive reproductions on the training part (the operator ensures alignment)."""
    worlds: int = 8               # per stream kind: aligned, jammed, insertion
    jam_offset: tuple[float, float] = (0.002, 0.003)   # m, where the jammed runs are aimed off the hole
    duration_s: float = 6.0


@dataclass(frozen=True)
class ClassifierConfig:
    """The grid search of Sec. 4 over the spectral features and the DDVFA vigilances."""
    windows: tuple[int, ...] = (32, 64)
    overlaps: tuple[float, ...] = (0.5, 0.75)
    pools: tuple[int, ...] = (2, 4)
    rho_lb: tuple[float, ...] = (0.6, 0.75)
    rho_ub: tuple[float, ...] = (0.85, 0.95)
    median_width: int = 5
    max_nodes: int = 32
    max_cats: int = 32


@dataclass(frozen=True)
class GMMConfig:
    ks: tuple[int, ...] = (1, 2, 3, 4)   # components, chosen by BIC
    regs: tuple[float, ...] = (0.01, 0.1, 1.0)   # covariance floors (standardised z), chosen on validation worlds
    validation_worlds: int = 6           # closed-loop validation worlds per candidate floor
    eps: float = 1e-3                    # eq. 22's epsilon


@dataclass(frozen=True)
class EvalConfig:
    methods: tuple[str, ...] = ("cic", "mpc", "mpvic", "umpc_art", "umpc_art_r", "umpc_art_r_stiff")
    parts: tuple[str, ...] = ("peg_cyl16", "peg_cyl8")
    condition: str = "uncertain"
    trials: int = 5               # per part and method
    episode_s: float = 10.0       # room for one retrieval (alignment, exploration and check again)
    plot: bool = True


@dataclass(frozen=True)
class UMPCARTConfig:
    # One training part per task family (the paper: the large cylinder peg, the 3-prong plug, the
    # wheel bearing); only the families of eval.parts are trained.
    train_parts: tuple[str, ...] = ("peg_cyl16", "plug_3prong", "brake_bearing")
    seed: int = 0
    backend: Literal["auto", "mujoco", "mjx"] = "auto"
    n_threads: int = 2
    log_hz: float = 50.0
    demo: DemoConfig = field(default_factory=DemoConfig)
    policy: PolicyConfig = field(default_factory=PolicyConfig)
    mpc: MPCConfig = field(default_factory=MPCConfig)
    compliance: ComplianceConfig = field(default_factory=ComplianceConfig)
    assist: AssistConfig = field(default_factory=AssistConfig)
    classifier: ClassifierConfig = field(default_factory=ClassifierConfig)
    gmm: GMMConfig = field(default_factory=GMMConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def trainer_of(self, part: str) -> str:
        """The training part whose skill ``part`` is evaluated with: the one of its task family."""
        from cmpjax.sim.tasks import get_task
        family = get_task(part).family
        return next(t for t in self.train_parts if get_task(t).family == family)

    @property
    def trainers(self) -> tuple[str, ...]:
        """The training parts that ``eval.parts`` needs, in the order of ``train_parts``."""
        used = {self.trainer_of(p) for p in self.eval.parts}
        return tuple(t for t in self.train_parts if t in used)

    def check(self) -> None:
        """Rules across fields and against the registries (called by ``harness.config.parse``)."""
        from cmpjax.methods import METHODS
        from cmpjax.sim.tasks import TASKS
        for name in (*self.train_parts, *self.eval.parts):
            if TASKS.get(name, what="part").paper != "umpc_art":
                raise ConfigError(f"part {name!r} is not a uMPC-ART scene; known: {', '.join(TASKS.names(paper='umpc_art'))}")
        from cmpjax.sim.tasks import get_task
        families = [get_task(t).family for t in self.train_parts]
        if len(set(families)) != len(families):
            raise ConfigError(f"train_parts must name one part per task family, got {list(self.train_parts)} "
                              f"(families {families})")
        for name in self.eval.parts:
            if get_task(name).family not in families:
                raise ConfigError(f"eval part {name!r} is of the {get_task(name).family!r} family, which no entry of "
                                  f"train_parts ({', '.join(self.train_parts)}) trains")
        for m in self.eval.methods:
            if METHODS.get(m, what="eval.methods entry").paper != "umpc_art":
                raise ConfigError(f"eval.methods entry {m!r} is not a uMPC-ART method; "
                                  f"known: {', '.join(METHODS.names(paper='umpc_art'))}")
        if not self.eval.methods or not self.eval.parts:
            raise ConfigError("eval.methods and eval.parts must each name at least one entry")
        for name in self.eval.parts:
            known = get_task(name).conditions
            if self.eval.condition not in known:
                raise ConfigError(f"eval.condition must be one of {', '.join(known)} (the conditions of {name}), "
                                  f"got {self.eval.condition!r}")
        for name, v, lo in (("eval.trials", self.eval.trials, 1), ("assist.worlds", self.assist.worlds, 2),
                            ("demo.n_basis", self.demo.n_basis, 2), ("mpc.horizon", self.mpc.horizon, 1),
                            ("mpc.every", self.mpc.every, 1), ("mpc.iterations", self.mpc.iterations, 1),
                            ("policy.n_confirm", self.policy.n_confirm, 1),
                            ("classifier.median_width", self.classifier.median_width, 1),
                            ("gmm.validation_worlds", self.gmm.validation_worlds, 1),
                            ("mpc.lateral_compliance", self.mpc.lateral_compliance, 0),
                            ("policy.explore_press_n", self.policy.explore_press_n, 0)):
            if v < lo:
                raise ConfigError(f"config key {name!r} must be >= {lo}, got {v}")
        for name, v in (("mpc.dt", self.mpc.dt), ("eval.episode_s", self.eval.episode_s),
                        ("assist.duration_s", self.assist.duration_s), ("log_hz", self.log_hz),
                        ("compliance.cic_k_lin", self.compliance.cic_k_lin), ("mpc.reach", self.mpc.reach),
                        ("compliance.mpvic_error_m", self.compliance.mpvic_error_m),
                        ("compliance.uncertainty_tau", self.compliance.uncertainty_tau)):
            if not v > 0:
                raise ConfigError(f"config key {name!r} must be > 0, got {v}")
        for name, (lo, hi) in (("compliance.k_lin", self.compliance.k_lin), ("compliance.k_ang", self.compliance.k_ang)):
            if not 0 <= lo <= hi:
                raise ConfigError(f"config key {name!r} must be (min, max) with 0 <= min <= max (a PSD "
                                  f"stiffness), got {(lo, hi)}")
        if not self.compliance.f_retract[0] <= self.compliance.f_retract[1] <= 0:
            raise ConfigError(f"config key 'compliance.f_retract' must be (min, max) <= 0 (eq. 25), "
                              f"got {self.compliance.f_retract}")
