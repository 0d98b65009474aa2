"""The controlled robot's proprioceptive state, what every controller reads (one world).

It lives in the control layer (the simulator fills it, ``cmpjax.sim.backends``; a real robot's
driver would), so that controllers import nothing from ``cmpjax.sim``.
"""
from __future__ import annotations

import jax.numpy as jnp
from flax import struct


@struct.dataclass
class RobotState:
    """Proprioceptive state of the controlled robot (one world).

    Attributes:
      q: (nq_arm,) joint positions [m or rad].
      qd: (nv_arm,) joint velocities.
      tcp_pos: (3,) TCP site position in the world/base frame [m].
      tcp_quat: (4,) TCP orientation, wxyz, ``T_world_tcp`` rotation.
      tcp_vel: (6,) TCP twist [linear m/s, angular rad/s] in the world frame (``jac @ qd``).
      jac: (6, nv_arm) world-frame TCP Jacobian, rows [linear; angular] (``mj_jacSite``).
      mass: (nv_arm, nv_arm) joint-space inertia matrix (``mj_fullM``, arm block).
      bias: (nv_arm,) Coriolis + gravity torque the controller must compensate:
        ``qfrc_bias - qfrc_gravcomp`` (so a body with MuJoCo gravcomp reports Coriolis only).
      tau_ext: (nv_arm,) external joint torques on the arm dofs: constraint forces (contacts, and
        the arm's own joint limits) + ``qfrc_applied`` + projected ``xfrc_applied``; the simulated
        analogue of the FR3's ``tau_ext_hat`` (input to ``sensing.estimate_wrench``).
    """

    q: jnp.ndarray
    qd: jnp.ndarray
    tcp_pos: jnp.ndarray
    tcp_quat: jnp.ndarray
    tcp_vel: jnp.ndarray
    jac: jnp.ndarray
    mass: jnp.ndarray
    bias: jnp.ndarray
    tau_ext: jnp.ndarray
