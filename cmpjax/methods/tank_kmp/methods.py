"""The energy-tank experiment's methods as rollout executors on a held pose (Energy tanks Sec. V-A).

Each gives ``executor(cfg, dt) -> ParamFn`` over :mod:`cmpjax.methods.tank_kmp.execution`; all
start from ``execution.init_hold`` with the config's KMP variance. None is trained.
"""
from __future__ import annotations

from cmpjax.control import energy_tank
from cmpjax.methods.tank_kmp import execution as ex
from cmpjax.sim import rollout


def tank_params(cfg, dt: float, fixed_pd: float | None = None) -> energy_tank.Params:
    """The config's tanks; ``fixed_pd`` pins the dissipation to one rate [W] for every variance."""
    t = cfg.tank
    lo, hi = (t.P_d_min, t.P_d_max) if fixed_pd is None else (fixed_pd, fixed_pd)
    return energy_tank.make_params(6, E_max=t.E_max, E_star=t.E_star, P_d_min=lo, P_d_max=hi,
                                   sigma2_min=t.sigma2_min, sigma2_max=t.sigma2_max, K_P=t.K_P, h_th=t.h_th,
                                   dissipation_floor=t.dissipation_floor, dt=dt)


class TankKMP:
    name = "tank_kmp"

    @staticmethod
    def executor(cfg, dt: float):
        return rollout.ParamFn(ex.hold_step, tank_params(cfg, dt))


class TankFixedPd:
    name = "tank_fixed_pd"

    @staticmethod
    def executor(cfg, dt: float):
        return rollout.ParamFn(ex.hold_step, tank_params(cfg, dt, fixed_pd=cfg.tank.fixed_pd))


class ForceThreshold:
    name = "force_threshold"

    @staticmethod
    def executor(cfg, dt: float):
        return rollout.ParamFn(ex.threshold_step, ex.threshold_params(cfg.eval.threshold, K_P=cfg.tank.K_P))
