"""The GIPD experiment's methods (GIPD Sec. IV): GIPD and its two baselines, registered in ``METHODS``."""
from cmpjax.methods import METHODS, MethodSpec

for _spec in (
    MethodSpec("gipd", "gipd", "method", "GIPD",
               "geometric interaction primitive diffusion: pose, stiffness and direction, admittance-gated executor",
               "cmpjax.methods.gipd.methods:GIPD"),
    MethodSpec("acp", "gipd", "baseline", "ACP",
               "adaptive compliance policy: diffusion over pose and a stiffness scalar, fixed executor",
               "cmpjax.methods.gipd.methods:ACP"),
    MethodSpec("dp", "gipd", "baseline", "DP",
               "Diffusion Policy: pose chunks at a fixed stiffness, no force coupling",
               "cmpjax.methods.gipd.methods:DP"),
):
    METHODS.register(_spec)
