"""Failure reason codes reported per world (``WorldStatus.reason``, int32).

Plain Python so that the ``mujoco`` backend's worker processes can use them without importing JAX.
"""
REASON_OK = 0
REASON_NAN = 1          # non-finite qpos/qvel/qacc after a step
REASON_DIVERGED = 2     # |qvel| exceeded the backend's divergence bound
REASON_SIM_WARNING = 3  # MuJoCo raised a warning (bad control, contact buffer full, ...)
REASON_NAMES = {REASON_OK: "ok", REASON_NAN: "nan", REASON_DIVERGED: "diverged",
                REASON_SIM_WARNING: "sim_warning"}
