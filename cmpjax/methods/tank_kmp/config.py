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
    threshold: tuple[float, ...] = (15.0, 15.0, 15.0, 3.0, 3.0, 3.0)   # force_threshold's F_th [N, Nm]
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
        for name, v in (("tank.K_P", self.tank.K_P), ("tank.sigma2", self.tank.sigma2), ("eval.threshold", self.eval.threshold)):
            if len(v) != 6:
                raise ConfigError(f"config key {name!r} needs 6 values [x, y, z, rx, ry, rz], got {len(v)}")
        for name, (lo, hi) in (("operator.force", self.operator.force), ("operator.distance", self.operator.distance),
                               ("operator.t_start", self.operator.t_start), ("operator.ramp_s", self.operator.ramp_s)):
            if not 0 <= lo <= hi:
                raise ConfigError(f"config key {name!r} must be a range 0 <= lo <= hi, got ({lo}, {hi})")
        if not all(1 <= k <= 7 for k in self.operator.links) or not self.operator.links:
            raise ConfigError(f"operator.links must name FR3 links 1..7, got {self.operator.links}")
        if self.eval.operators < 1 or not self.episode_s > 0 or not self.log_hz > 0:
            raise ConfigError("eval.operators >= 1, episode_s > 0 and log_hz > 0 are needed")
