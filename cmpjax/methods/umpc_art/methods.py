"""uMPC-ART and its baselines (uMPC-ART Sec. 4) as per-world settings of one closed loop.

Each method is a ``knobs(cfg) -> closed_loop.Knobs`` for one world (``cfg``: the experiment's
:class:`~cmpjax.methods.umpc_art.config.UMPCARTConfig`). They share the learned skill (the stage
wDMPs, the classifier and the GMM of the learning protocol), so there is nothing to train per
method; ``uses_classifier`` says whether the method reads the learned models at all.
"""
from __future__ import annotations

from cmpjax.methods.umpc_art import closed_loop as cl


class CIC:
    """Cartesian impedance at a fixed isotropic stiffness: the wDMPs tracked with their wrench as
    feed-forward, straight from alignment to insertion."""
    name, uses_classifier = "cic", False

    @staticmethod
    def knobs(cfg) -> cl.Knobs:
        c = cfg.compliance
        return cl.make_knobs(mpc=False, law=cl.LAW_ISOTROPIC, k_lin=(c.cic_k_lin, c.cic_k_lin),
                             k_ang=(c.cic_k_ang, c.cic_k_ang), retract=False, explore_s=0.0,
                             check_alignment=False, max_retries=0)


class MPC:
    """The AMPC with ``K = D = 0`` in eq. 18 (only ``lambda_d`` = the wDMP wrench), no exploration."""
    name, uses_classifier = "mpc", False

    @staticmethod
    def knobs(cfg) -> cl.Knobs:
        return cl.make_knobs(mpc=True, law=cl.LAW_UNCERTAINTY, k_lin=(0.0, 0.0), k_ang=(0.0, 0.0), retract=False,
                             explore_s=0.0, check_alignment=False, max_retries=0)


class MPVIC:
    """MPC with a CIM whose stiffness rises with the pose error; ``lambda_d = lambda_stage``;
    exploration, then insertion without an alignment check."""
    name, uses_classifier = "mpvic", False

    @staticmethod
    def knobs(cfg) -> cl.Knobs:
        c = cfg.compliance
        return cl.make_knobs(mpc=True, law=cl.LAW_POSE_ERROR, k_lin=c.k_lin, k_ang=c.k_ang, retract=False,
                             explore_s=cfg.policy.explore_s, check_alignment=False, max_retries=0)


class UMPCART:
    """uMPC-ART: uncertainty-adapted CIM (eqs. 23-25), exploration, the ART alignment check; a
    failed check aborts (no retrieval)."""
    name, uses_classifier = "umpc_art", True
    retries = 0

    @classmethod
    def knobs(cls, cfg) -> cl.Knobs:
        c = cfg.compliance
        return cl.make_knobs(mpc=True, law=cl.LAW_UNCERTAINTY, k_lin=c.k_lin, k_ang=c.k_ang, retract=True,
                             explore_s=cfg.policy.explore_s, check_alignment=True, max_retries=cls.retries)


class UMPCARTRetrieval(UMPCART):
    """uMPC-ART r+: one retrieval (retreat and redo alignment, exploration, check) after a failed check."""
    name, retries = "umpc_art_r", 1


class UMPCARTStiff(UMPCARTRetrieval):
    """uMPC-ART r+ stiff: the stiffness fixed at ``K_max`` (and ``D`` at its ``D_max``)."""
    name = "umpc_art_r_stiff"

    @classmethod
    def knobs(cls, cfg) -> cl.Knobs:
        c = cfg.compliance
        return cl.make_knobs(mpc=True, law=cl.LAW_UNCERTAINTY, k_lin=(c.k_lin[1], c.k_lin[1]),
                             k_ang=(c.k_ang[1], c.k_ang[1]), retract=True, explore_s=cfg.policy.explore_s,
                             check_alignment=True, max_retries=cls.retries)
