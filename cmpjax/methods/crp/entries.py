"""The CRP experiments' methods (CRP Sec. A), registered in ``METHODS``."""
from cmpjax.methods import METHODS, MethodSpec

for _spec in (
    MethodSpec("crp", "crp", "method", "CRP",
               "ACT-style CVAE over joint positions and motor currents predicting compliance reference positions (eqs. 4-18)",
               "cmpjax.methods.crp.methods:CRP"),
    MethodSpec("crp_position_only", "crp", "baseline", "Position only",
               "the same predictor and training without the motor currents",
               "cmpjax.methods.crp.methods:CRPPositionOnly"),
    MethodSpec("fixed_closure", "crp", "baseline", "Fixed closure",
               "closes to the demonstrations' median final closure for every object, on the glove's timing",
               "cmpjax.methods.crp.methods:FixedClosureMethod"),
):
    METHODS.register(_spec)
