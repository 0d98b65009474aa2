"""The energy-tank experiment's methods as rollout executors (Energy tanks Sec. V).

Each gives ``executor(cfg, dt) -> ParamFn`` on a held pose (Sec. V-A, from ``execution.init_hold``)
and ``skill_executor(cfg, dt, skill, F_th) -> ParamFn`` on the learned bearing-ring skill (Sec. V-B,
from ``execution.init_skill``), over :mod:`cmpjax.methods.tank_kmp.execution`. None is trained;
the threshold's ``F_th`` is tuned on validation operators (``eval.detection.tune_thresholds``).
"""
from __future__ import annotations

import math

from cmpjax.control import energy_tank
from cmpjax.methods.tank_kmp import execution as ex
from cmpjax.primitives import kmp
from cmpjax.sim import rollout


def tank_params(cfg, dt: float, fixed_pd: float | None = None) -> energy_tank.Params:
    """The config's tanks; ``fixed_pd`` pins the dissipation to one rate [W] for every variance."""
    t = cfg.tank
    lo, hi = (t.P_d_min, t.P_d_max) if fixed_pd is None else (fixed_pd, fixed_pd)
    return energy_tank.make_params(6, E_max=t.E_max, E_star=t.E_star, P_d_min=lo, P_d_max=hi,
                                   sigma2_min=t.sigma2_min, sigma2_max=t.sigma2_max, K_P=t.K_P, h_th=t.h_th,
                                   dissipation_floor=t.dissipation_floor, dt=dt,
                                   variance_map=getattr(t, "variance_map", "linear"))


def kmp_params(cfg) -> kmp.KMPParams:
    s = cfg.skill
    return kmp.KMPParams(lengthscale=s.lengthscale, lambda1=s.lambda1, lambda2=s.lambda2, alpha=s.alpha)


def _skill(step, cfg, dt, skill, F_th, fixed_pd=None):
    params = ex.skill_params(skill, tank_params(cfg, dt, fixed_pd), kmp_params(cfg), gamma=cfg.skill.gamma,
                             window=cfg.skill.window, **({} if F_th is None else {"F_th": F_th}))
    return rollout.ParamFn(step, params)


class TankKMP:
    name = "tank_kmp"

    @staticmethod
    def executor(cfg, dt: float, F_th=None):
        return rollout.ParamFn(ex.hold_step, tank_params(cfg, dt))

    @staticmethod
    def skill_executor(cfg, dt: float, skill, F_th=None):
        return _skill(ex.skill_tank_step, cfg, dt, skill, F_th)


class TankFixedPd:
    name = "tank_fixed_pd"

    @staticmethod
    def executor(cfg, dt: float, F_th=None):
        return rollout.ParamFn(ex.hold_step, tank_params(cfg, dt, fixed_pd=cfg.tank.fixed_pd))

    @staticmethod
    def skill_executor(cfg, dt: float, skill, F_th=None):
        return _skill(ex.skill_tank_step, cfg, dt, skill, F_th, fixed_pd=cfg.tank.fixed_pd)


class ForceThreshold:
    name = "force_threshold"

    @staticmethod
    def executor(cfg, dt: float, F_th=None):
        if F_th is None:
            raise ValueError("force_threshold needs its tuned thresholds F_th (the experiment's threshold stage)")
        return rollout.ParamFn(ex.threshold_step, ex.threshold_params(F_th, K_P=cfg.tank.K_P))

    @staticmethod
    def skill_executor(cfg, dt: float, skill, F_th=None):
        return _skill(ex.skill_threshold_step, cfg, dt, skill, F_th)


class NoCorrection:
    name = "no_correction"

    @staticmethod
    def executor(cfg, dt: float, F_th=None):
        """The held pose at ``K_P``: a threshold no force reaches."""
        return rollout.ParamFn(ex.threshold_step, ex.threshold_params(math.inf, K_P=cfg.tank.K_P))

    @staticmethod
    def skill_executor(cfg, dt: float, skill, F_th=None):
        return _skill(ex.skill_plain_step, cfg, dt, skill, F_th)
