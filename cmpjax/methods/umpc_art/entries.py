"""The uMPC-ART experiment's methods (uMPC-ART Sec. 4), registered in ``METHODS``."""
from cmpjax.methods import METHODS, MethodSpec

for _spec in (
    MethodSpec("cic", "umpc_art", "baseline", "CIC",
               "Cartesian impedance, fixed stiffness, null-space posture; no exploration, no alignment check",
               "cmpjax.methods.umpc_art.methods:CIC"),
    MethodSpec("mpc", "umpc_art", "baseline", "MPC",
               "the MPC with K = D = 0 in the contact model; no exploration, no alignment check",
               "cmpjax.methods.umpc_art.methods:MPC"),
    MethodSpec("mpvic", "umpc_art", "baseline", "MPVIC",
               "MPC whose stiffness grows with the pose error, lambda_d = lambda_stage, no alignment check",
               "cmpjax.methods.umpc_art.methods:MPVIC"),
    MethodSpec("umpc_art", "umpc_art", "method", "uMPC-ART",
               "uncertainty-adaptive MPC, exploration and ART alignment check, no retrieval",
               "cmpjax.methods.umpc_art.methods:UMPCART"),
    MethodSpec("umpc_art_r", "umpc_art", "method", "uMPC-ART r+",
               "uMPC-ART with retrieval after a failed alignment check",
               "cmpjax.methods.umpc_art.methods:UMPCARTRetrieval"),
    MethodSpec("umpc_art_r_stiff", "umpc_art", "baseline", "uMPC-ART r+ stiff",
               "uMPC-ART r+ with the stiffness fixed at K_max (ablation)",
               "cmpjax.methods.umpc_art.methods:UMPCARTStiff"),
):
    METHODS.register(_spec)
