"""The energy-tank experiment's methods (Energy tanks Sec. V), registered in ``METHODS``."""
from cmpjax.methods import METHODS, MethodSpec

for _spec in (
    MethodSpec("tank_kmp", "tank_kmp", "method", "Tanks (uncertainty-aware P_d)",
               "per-DoF energy tanks with the dissipation from the KMP variance (eqs. 3-4, 14-17)",
               "cmpjax.methods.tank_kmp.methods:TankKMP"),
    MethodSpec("tank_fixed_pd", "tank_kmp", "baseline", "Tanks (fixed P_d)",
               "the same tanks with one fixed dissipation rate for every DoF",
               "cmpjax.methods.tank_kmp.methods:TankFixedPd"),
    MethodSpec("force_threshold", "tank_kmp", "baseline", "Force threshold",
               "a DoF is corrected while its sensed force exceeds a threshold",
               "cmpjax.methods.tank_kmp.methods:ForceThreshold"),
    MethodSpec("no_correction", "tank_kmp", "baseline", "No correction",
               "the skill at its nominal stiffness, whatever anyone does",
               "cmpjax.methods.tank_kmp.methods:NoCorrection"),
):
    METHODS.register(_spec)
