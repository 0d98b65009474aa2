"""The energy-tank fixed-pose experiment's typed config (every key, its type and its one default;
no JAX import). Defaults are the paper's Sec. V-A where it gives them (E_max = 1 J, E* = 0.5 J,
P_d in [0.01, 0.5] W, sigma2 in [0.01, 1], K_P = diag(1000 x3, 100 x3), Sigma = diag(0.1, 1.0,
0.001) for x, y, z, h_th = 0.8) and the small CPU preset's otherwise.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from cmpjax.harness.config import ConfigError

DIRECTIONS = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0),
              "-x": (-1.0, 0.0, 0.0), "-y": (0.0, -1.0, 0.0), "-z": (0.0, 0.0, -1.0)}


@dataclass(frozen=True)
class TankConfig:
    """Per-DoF energy tanks (Energy tanks eqs. 3-4, 14-16); 6-tuples are [x, y, z, rx, ry, rz]."""
    E_max: float = 1.0
    E_star: float = 0.5
    P_d_min: float = 0.01
    P_d_max: float = 0.5
    sigma2_min: float = 0.01
    sigma2_max: float = 1.0
    K_P: tuple[float, ...] = (1000.0, 1000.0, 1000.0, 100.0, 100.0, 100.0)
    h_th: float = 0.8
    dissipation_floor: float = 0.05
    sigma2: tuple[float, ...] = (0.1, 1.0, 0.001, 0.01, 0.01, 0.01)   # the held pose's KMP variance
    fixed_pd: float = 0.01        # the fixed-P_d baseline's dissipation [W] (the paper's smallest)


@dataclass(frozen=True)
class OperatorConfig:
    """The simulated operators (``cmpjax.sim.operator.sample_operators``): uniform ranges."""
    force: tuple[float, float] = (35.0, 60.0)       # N: above sqrt(2 K_P E*) = 32 N, or no tank fills
    distance: tuple[float, float] = (0.03, 0.08)    # m the person means to move the TCP
    t_start: tuple[float, float] = (0.5, 1.5)
    ramp_s: tuple[float, float] = (0.2, 0.5)
    links: tuple[int, ...] = (5, 6, 7)              # where the hand goes: forearm to wrist


@dataclass(frozen=True)
class EvalConfig:
    methods: tuple[str, ...] = ("tank_kmp", "tank_fixed_pd", "force_threshold")
    directions: tuple[str, ...] = ("x", "y", "z")   # corrections the operators mean (world axes)
    operators: int = 50           # operators per direction (the same for every method)
    validation_operators: int = 20   # other operators per direction: force_threshold's F_th is tuned on them
    grace_s: float = 0.5          # a trigger this long after an intention still answers it
    observer_hz: float = 8.0      # wrench low-pass (the momentum observer's K_o / 2 pi, K_o = 50 1/s)
    plot: bool = True


@dataclass(frozen=True)
class TankFixedPoseConfig:
    seed: int = 0
    backend: Literal["auto", "mujoco", "mjx"] = "mujoco"
    n_threads: int = 2
    parallel: Literal["process", "thread"] = "process"
    episode_s: float = 6.0
    log_hz: float = 100.0
    tank: TankConfig = field(default_factory=TankConfig)
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)

    def check(self) -> None:
        from cmpjax.methods import METHODS
        for m in self.eval.methods:
            if METHODS.get(m, what="eval.methods entry").paper != "tank_kmp":
                raise ConfigError(f"eval.methods entry {m!r} is not an energy-tank-experiment method; "
                                  f"known: {', '.join(METHODS.names(paper='tank_kmp'))}")
        for d in self.eval.directions:
            if d not in DIRECTIONS:
                raise ConfigError(f"eval.directions entry {d!r} is not one of {tuple(DIRECTIONS)}")
        for name, v in (("tank.K_P", self.tank.K_P), ("tank.sigma2", self.tank.sigma2)):
            if len(v) != 6:
                raise ConfigError(f"config key {name!r} needs 6 values [x, y, z, rx, ry, rz], got {len(v)}")
        for name, (lo, hi) in (("operator.force", self.operator.force), ("operator.distance", self.operator.distance),
                               ("operator.t_start", self.operator.t_start), ("operator.ramp_s", self.operator.ramp_s)):
            if not 0 <= lo <= hi:
                raise ConfigError(f"config key {name!r} must be a range 0 <= lo <= hi, got ({lo}, {hi})")
        if not all(1 <= k <= 7 for k in self.operator.links) or not self.operator.links:
            raise ConfigError(f"operator.links must name FR3 links 1..7, got {self.operator.links}")
        if self.eval.operators < 1 or self.eval.validation_operators < 1 or not self.episode_s > 0 or not self.log_hz > 0:
            raise ConfigError("eval.operators >= 1, eval.validation_operators >= 1, episode_s > 0 and log_hz > 0 are needed")


@dataclass(frozen=True)
class RingTankConfig:
    """The bearing-ring tanks (Energy tanks Sec. V-B): 6-tuples are [x, y, z, rx, ry, rz].
    ``variance_map``: eq. 15 as a linear or a log interpolation of the variance (a
    reconstruction; the paper's range spans two decades, 1e-4 to 1e-2, and the demonstrations'
    variances sit in its lower decade, where the linear map leaves P_d within 10% of P_d_min)."""
    E_max: tuple[float, ...] = (0.4, 0.4, 0.4, 0.35, 0.6, 0.6)
    E_star: tuple[float, ...] = (0.36, 0.36, 0.36, 0.33, 0.58, 0.58)
    P_d_min: float = 0.01
    P_d_max: float = 0.8
    sigma2_min: float = 1e-4
    sigma2_max: float = 1e-2
    variance_map: Literal["linear", "log"] = "log"
    K_P: tuple[float, ...] = (1000.0, 1000.0, 1000.0, 100.0, 100.0, 100.0)
    h_th: float = 0.8
    dissipation_floor: float = 0.05
    fixed_pd: float = 0.01


@dataclass(frozen=True)
class SkillConfig:
    """Demonstrations and the KMP (Sec. V-B). The paper's 40 s task has N = 200 inputs and
    l = 7e-3 of it (0.2 s apart, 0.28 s); this 10 s skill keeps those in seconds: N = 50 and
    l = 0.028 of its duration. ``n_components`` is 24, not the paper's 12: 12 Gaussians leave up to
    2.8 cm between the GMR mean and the demonstrations of this faster, 13-keyframe skill."""
    demos: int = 3
    n_components: int = 24
    n_ref: int = 50
    lengthscale: float = 0.028
    lambda1: float = 1e-3
    lambda2: float = 1e-2
    alpha: float = 1.0
    window: int = 30
    gamma: float = 1e-5


@dataclass(frozen=True)
class RingOperatorConfig:
    """The simulated operators (``sim.operator.sample_guides``): one push lifts the arm over the
    obstacle (+z, aim from ``obstacle_from`` up to ``obstacle_level`` [m]), one moves it over to the
    moved station (+x, aim from the old station to the new one, ``station_aim`` [m] off the exact
    spot); each aim moves to its end over its ``*_lead`` seconds; uniform ranges."""
    force: tuple[float, float] = (30.0, 50.0)
    ramp_s: tuple[float, float] = (0.2, 0.4)
    links: tuple[int, ...] = (5, 6, 7)
    obstacle_from: tuple[float, float] = (0.17, 0.19)
    obstacle_level: tuple[float, float] = (0.26, 0.29)
    obstacle_start: tuple[float, float] = (0.1, 0.4)
    obstacle_end: tuple[float, float] = (2.3, 2.7)
    obstacle_lead: tuple[float, float] = (0.8, 1.2)
    station_aim: tuple[float, float] = (-0.002, 0.004)
    station_start: tuple[float, float] = (6.4, 6.8)
    station_end: tuple[float, float] = (8.7, 9.0)
    station_lead: tuple[float, float] = (0.5, 0.8)


@dataclass(frozen=True)
class RingEvalConfig:
    methods: tuple[str, ...] = ("tank_kmp", "tank_fixed_pd", "force_threshold", "no_correction")
    operators: int = 60                 # evaluation operators (worlds) per method, the same for every method
    validation_operators: int = 20      # other operators and worlds: the threshold is tuned on them
    grace_s: float = 0.5
    observer_hz: float = 8.0
    plot: bool = True


@dataclass(frozen=True)
class TankRingConfig:
    seed: int = 0
    backend: Literal["auto", "mujoco", "mjx"] = "mujoco"
    n_threads: int = 2
    parallel: Literal["process", "thread"] = "process"
    log_hz: float = 50.0
    tank: RingTankConfig = field(default_factory=RingTankConfig)
    skill: SkillConfig = field(default_factory=SkillConfig)
    operator: RingOperatorConfig = field(default_factory=RingOperatorConfig)
    eval: RingEvalConfig = field(default_factory=RingEvalConfig)

    def check(self) -> None:
        from cmpjax.methods import METHODS
        for m in self.eval.methods:
            if METHODS.get(m, what="eval.methods entry").paper != "tank_kmp":
                raise ConfigError(f"eval.methods entry {m!r} is not an energy-tank-experiment method; "
                                  f"known: {', '.join(METHODS.names(paper='tank_kmp'))}")
        for name in ("E_max", "E_star", "K_P"):
            if len(getattr(self.tank, name)) != 6:
                raise ConfigError(f"config key 'tank.{name}' needs 6 values [x, y, z, rx, ry, rz]")
        if not all(0 <= s < m for s, m in zip(self.tank.E_star, self.tank.E_max)):
            raise ConfigError(f"tank.E_star must be in [0, tank.E_max) per DoF, got {self.tank.E_star} and {self.tank.E_max}")
        o = self.operator
        for name in ("force", "ramp_s", "obstacle_from", "obstacle_level", "obstacle_start", "obstacle_end",
                     "obstacle_lead", "station_aim", "station_start", "station_end", "station_lead"):
            lo, hi = getattr(o, name)
            if lo > hi:
                raise ConfigError(f"config key 'operator.{name}' must be a range lo <= hi, got ({lo}, {hi})")
        if not o.links or not all(1 <= k <= 7 for k in o.links):
            raise ConfigError(f"operator.links must name FR3 links 1..7, got {o.links}")
        s = self.skill
        if s.demos < 1 or s.n_ref < s.window or s.window < 2 or s.n_components < 1:
            raise ConfigError("need skill.demos >= 1, skill.n_components >= 1 and 2 <= skill.window <= skill.n_ref")
        if self.eval.operators < 1 or self.eval.validation_operators < 1 or not self.log_hz > 0:
            raise ConfigError("eval.operators >= 1, eval.validation_operators >= 1 and log_hz > 0 are needed")
