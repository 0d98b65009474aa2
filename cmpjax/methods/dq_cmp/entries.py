"""The DQ-CMP experiment's methods (DQ-CMP Sec. V-B), registered in ``METHODS``."""
from cmpjax.methods import METHODS, MethodSpec

for _spec in (
    MethodSpec("dq_cmp", "dq_cmp", "method", "DQ-CMP",
               "dual-quaternion DMP + GP-predicted wrench primitive as feed-forward, screw-error impedance",
               "cmpjax.methods.dq_cmp.methods:DQCMP"),
    MethodSpec("dq_dmp", "dq_cmp", "baseline", "DQ-DMP",
               "the same dual-quaternion DMP and impedance without the wrench feed-forward",
               "cmpjax.methods.dq_cmp.methods:DQDMP"),
):
    METHODS.register(_spec)
