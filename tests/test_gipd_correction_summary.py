"""benchmarks/measure_gipd_correction.py's per-episode summary against hand-built episodes."""
import importlib.util
from pathlib import Path

import numpy as np

from cmpjax.methods.gipd.episodes import Episodes

ROOT = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location("measure_gipd_correction",
                                                  ROOT / "benchmarks" / "measure_gipd_correction.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_summary_splits_the_command_into_nominal_and_correction():
    """One episode of 10 entries: the TCP at rest, the nominal 2 mm ahead along x and 5 mm up, the
    correction 30 mm (rho_max) along n = (0.6, 0, -0.8) in the last half, a 4 N reaction against n."""
    E, T = 1, 10
    z = lambda *s: np.zeros((E, T) + s, np.float32)
    n = np.broadcast_to(np.array([0.6, 0.0, -0.8], np.float32), (E, T, 3)).copy()
    rho = z(); rho[:, 5:] = 0.03
    nominal = z(3); nominal[..., 0], nominal[..., 2] = 0.002, 0.005
    wrench = z(6); wrench[..., :3] = -4.0 * n
    K = np.broadcast_to(np.diag([700.0, 0.0, 1500.0]).astype(np.float32), (E, T, 3, 3)).copy()
    progress = np.linspace(0, 0.5, T, dtype=np.float32)[None]
    eps = Episodes(tcp_pos=z(3), tcp_quat=z(4), tcp_vel=z(6), ref_pos=nominal + rho[..., None] * n,
                   ref_quat=z(4), ref_K=K, wrench=wrench, obs=z(2), events=np.zeros((E, T, 4), bool),
                   progress=progress, success=np.zeros(E, bool), failed=np.zeros(E, bool),
                   reason=np.zeros(E, np.int32), gate=(rho > 0).astype(np.float32), rho=rho, A=z(), Z=z(),
                   log_dt=0.02, stride=5, nominal_pos=nominal, direction=n)
    s = _module().summarise(eps, 0.03, frames=2)[0]
    assert s["outcome"] == "timeout" and s["peak_progress"] == 0.5
    assert s["peak_push_N"] == 4.0 and s["at_rho_max_share"] == 0.5
    assert s["t_s"] == [0.0, 0.18]
    assert s["nominal_minus_tcp_x_mm"] == [2.0, 2.0] and s["nominal_minus_tcp_z_mm"] == [5.0, 5.0]
    assert s["correction_x_mm"] == [0.0, 18.0] and s["correction_z_mm"] == [0.0, -24.0]
    assert s["gate"] == [0.0, 1.0] and s["K_xx"] == [700.0, 700.0] and s["K_zz"] == [1500.0, 1500.0]
