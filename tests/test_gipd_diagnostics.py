"""The GIPD diagnostics in benchmarks/ (measure_gipd_correction, choose_gipd_executor,
measure_lego_alignment, measure_gipd_position_error, measure_object_reliance) against hand-built episodes whose answers
are known by construction."""
import numpy as np
import pytest

from cmpjax.methods.gipd.episodes import Episodes
from cmpjax.sim.tasks import lego
from conftest import load_script


def _episodes(E=1, T=10, obs_dim=2, **over):
    z = lambda *s: np.zeros((E, T) + s, np.float32)
    kw = dict(tcp_pos=z(3), tcp_quat=z(4), tcp_vel=z(6), ref_pos=z(3), ref_quat=z(4), ref_K=z(3, 3),
              wrench=z(6), obs=z(obs_dim), events=np.zeros((E, T, 4), bool), progress=z(),
              success=np.zeros(E, bool), failed=np.zeros(E, bool), reason=np.zeros(E, np.int32),
              gate=z(), rho=z(), A=z(), Z=z(), log_dt=0.02, stride=5)
    kw.update(over)
    return Episodes(**kw)


def _correction_episode():
    """One episode of 10 entries: the TCP at rest, the nominal 2 mm ahead along x and 5 mm up, the
    correction 30 mm (rho_max) along n = (0.6, 0, -0.8) in the last half, a 4 N reaction against n."""
    E, T = 1, 10
    n = np.broadcast_to(np.array([0.6, 0.0, -0.8], np.float32), (E, T, 3)).copy()
    rho = np.zeros((E, T), np.float32); rho[:, 5:] = 0.03
    nominal = np.zeros((E, T, 3), np.float32); nominal[..., 0], nominal[..., 2] = 0.002, 0.005
    wrench = np.zeros((E, T, 6), np.float32); wrench[..., :3] = -4.0 * n
    K = np.broadcast_to(np.diag([700.0, 0.0, 1500.0]).astype(np.float32), (E, T, 3, 3)).copy()
    return _episodes(ref_pos=nominal + rho[..., None] * n, ref_K=K, wrench=wrench,
                     progress=np.linspace(0, 0.5, T, dtype=np.float32)[None], gate=(rho > 0).astype(np.float32),
                     rho=rho, nominal_pos=nominal, direction=n)


def test_summary_splits_the_command_into_nominal_and_correction():
    s = load_script("benchmarks", "measure_gipd_correction").summarise(_correction_episode(), 0.03, frames=2)[0]
    assert s["outcome"] == "timeout" and s["peak_progress"] == 0.5
    assert s["peak_push_N"] == 4.0 and s["at_rho_max_share"] == 0.5
    assert s["t_s"] == [0.0, 0.18]
    assert s["nominal_minus_tcp_x_mm"] == [2.0, 2.0] and s["nominal_minus_tcp_z_mm"] == [5.0, 5.0]
    assert s["correction_x_mm"] == [0.0, 18.0] and s["correction_z_mm"] == [0.0, -24.0]
    assert s["gate"] == [0.0, 1.0] and s["K_xx"] == [700.0, 700.0] and s["K_zz"] == [1500.0, 1500.0]


def test_executor_candidate_summary():
    s = load_script("benchmarks", "choose_gipd_executor").candidate_summary(_correction_episode(), 0.03)
    assert s == {"successes": 0, "n": 1, "outcomes": {"timeout": 1}, "median_peak_push_N": 4.0,
                 "median_at_rho_max_share": 0.5}
    with pytest.raises(ValueError, match="direction"):
        _episodes().push_along_direction()


def test_lego_alignment_at_the_post_top():
    """Two bricks lowered straight down onto the post (at x = 0.5 m): 0.5 mm off (inside the
    chamfer; it goes on to the seat) and 3 mm off in y (it lands on the post top and stays)."""
    mod = load_script("benchmarks", "measure_lego_alignment")
    d = lego.CAP_T + lego.CAVITY_DEPTH
    q_down = np.array([0.0, 1.0, 0.0, 0.0], np.float32)         # 180 deg about x: the tool's z points down
    tcp = np.array([[0.1, 0.2, 0.3]], np.float32)
    np.testing.assert_allclose(mod.opening_positions(tcp, q_down[None]), [[0.1, 0.2, 0.3 - d]], atol=1e-7)

    E, T = 2, 8
    top = lego.POST_H
    height = np.array([[8, 6, 4, 2, 0, -2, -4, -6], [8, 6, 4, 2, 0, 0, 0, 0]], np.float32) * 1e-3
    opening = np.zeros((E, T, 3), np.float32)
    opening[..., 0] = 0.5 + np.array([0.0005, 0.0])[:, None]
    opening[..., 1] = np.array([0.0, 0.003])[:, None]
    opening[..., 2] = top + height
    obs = np.zeros((E, T, 14), np.float32)
    obs[..., 7] = 0.5
    eps = _episodes(E, T, 14, tcp_pos=opening + np.array([0, 0, d], np.float32),
                    tcp_quat=np.broadcast_to(q_down, (E, T, 4)).copy(), obs=obs,
                    progress=np.clip(-height / lego.SEAT_DEPTH, 0, 1), success=np.array([True, False]))
    a = mod.alignment(eps)
    np.testing.assert_allclose(a["lateral_mm"], [0.5, 3.0], atol=1e-3)
    assert a["landed_outside_chamfer"] == 1 and a["failures_outside_chamfer"] == 1
    assert a["outcomes"] == ["success", "timeout"] and a["successes"] == 1


def test_position_errors_split_lateral_from_vertical():
    """Plans off their targets by (3, 4, 0) mm laterally and 2 mm down: lateral 5 mm, vertical 2 mm."""
    mod = load_script("benchmarks", "measure_gipd_position_error")
    target = np.zeros((4, 16, 3), np.float32)
    pred = target.copy()
    pred[:, 8] = [0.003, 0.004, -0.002]
    pred[3, 15] = [0.0, 0.0, 0.01]
    e = mod.position_errors(pred, target, {"step_1": 1, "step_8": 8, "step_15": 15})
    assert e["step_1"] == {"lateral_median_mm": 0.0, "lateral_p90_mm": 0.0,
                           "vertical_median_mm": 0.0, "vertical_p90_mm": 0.0}
    assert e["step_8"]["lateral_median_mm"] == 5.0 and e["step_8"]["vertical_p90_mm"] == 2.0
    assert e["step_15"]["vertical_median_mm"] == 0.0 and e["step_15"]["vertical_p90_mm"] == 7.0   # 90th pct of [0, 0, 0, 10]


def test_position_errors_measure_the_rotation_angle():
    """A plan yawed 10 degrees off its target at step 8 (and q ~ -q elsewhere: the same rotation)."""
    mod = load_script("benchmarks", "measure_gipd_position_error")
    target_q = np.broadcast_to(np.array([1.0, 0.0, 0.0, 0.0]), (2, 16, 4)).copy()
    pred_q = -target_q
    h = np.radians(10.0) / 2
    pred_q[:, 8] = [np.cos(h), 0.0, 0.0, np.sin(h)]
    p = np.zeros((2, 16, 3))
    e = mod.position_errors(p, p, {"step_1": 1, "step_8": 8}, pred_q, target_q)
    assert e["step_1"]["rotation_median_deg"] == 0.0
    assert e["step_8"]["rotation_median_deg"] == 10.0 and e["step_8"]["rotation_p90_deg"] == 10.0


def test_object_reliance_counterfactuals_and_distances():
    """The counterfactual histories swap exactly one block of channels; the plan distances are the
    largest position gap (mm) and the mean angle between the directions (deg)."""
    from types import SimpleNamespace as NS
    mod = load_script("benchmarks", "measure_object_reliance")
    obs = np.arange(2 * 3 * 9, dtype=np.float32).reshape(2, 3, 9)
    first = -np.ones((2, 9), np.float32)
    obj = mod.counterfactual_obs(obs, first, "object")
    rob = mod.counterfactual_obs(obs, first, "robot")
    assert np.array_equal(obj[..., :7], obs[..., :7]) and np.all(obj[..., 7:] == -1)
    assert np.array_equal(rob[..., 7:], obs[..., 7:]) and np.all(rob[..., :7] == -1)
    p = np.zeros((1, 4, 3)); n = np.broadcast_to([0.0, 0.0, 1.0], (1, 4, 3))
    p2 = p.copy(); p2[0, 2, 0] = 0.003                        # 3 mm at one step
    c, s_ = np.cos(np.radians(30)), np.sin(np.radians(30))
    n2 = np.array(n); n2[0, :2] = [s_, 0.0, c]                  # 30 deg on half the steps
    dp, dn = mod.plan_distance(NS(p=p, n=n), NS(p=p2, n=n2))
    np.testing.assert_allclose(dp, [3.0], rtol=1e-6)
    np.testing.assert_allclose(dn, [15.0], rtol=1e-4)
    rows = mod.summarise(np.array([0.0, 0.5]), np.array([1.0, 2.0]), {"x": (np.array([1.0, 3.0]), np.array([0.0, 4.0]))})
    assert [r["windows"] for r in rows] == [1, 1] and rows[1]["x"]["dp_mm_median"] == 3.0
