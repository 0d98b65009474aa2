"""Intention-detection scores (cmpjax.eval.detection) on timelines whose answers are known."""
import numpy as np
import pytest

from cmpjax.eval import detection


def _timeline(T=100, M=3):
    return np.zeros((T, M), bool)


def test_detection_latency_and_false_alarms_on_known_timelines():
    dt = 0.01
    want, trig = _timeline(), _timeline()
    want[20:60, 1] = True                  # DoF 1 meant from 0.20 s to 0.59 s
    trig[35:70, 1] = True                  # noticed at 0.35 s (latency 0.15 s), held 0.1 s past the end
    trig[90:95, 1] = True                  # a second trigger 0.31 s after the intention: outside a 0.2 s grace
    trig[10:12, 2] = True                  # DoF 2 never meant: a false alarm
    out = detection.intention_events(trig, want, dt, grace_s=0.2)
    np.testing.assert_array_equal(out["intended"], [False, True, False])
    np.testing.assert_array_equal(out["detected"], [False, True, False])
    assert out["latency_s"][1] == pytest.approx(0.15)
    assert np.isnan(out["latency_s"][0]) and np.isnan(out["latency_s"][2])
    np.testing.assert_array_equal(out["false_alarm"], [False, True, True])
    c = out["ticks"]
    np.testing.assert_allclose([c.tp[1], c.fp[1], c.fn[1]], [25, 15, 15])     # 35-59 hit; 60-69, 90-94; 20-34
    # A longer grace forgives the late trigger; a trigger only before the intention is no detection.
    assert not detection.intention_events(trig, want, dt, grace_s=0.4)["false_alarm"][1]
    early = _timeline()
    early[5:15, 1] = True
    assert not detection.intention_events(early, want, dt, grace_s=0.05)["detected"][1]


def test_batched_worlds_and_bad_input():
    want = np.zeros((4, 50, 6), bool)
    want[:, 10:30, 0] = True
    trig = np.roll(want, 5, axis=1)
    out = detection.intention_events(trig, want, 0.02)
    assert out["detected"].shape == (4, 6) and out["detected"][:, 0].all()
    np.testing.assert_allclose(out["latency_s"][:, 0], 0.1)
    with pytest.raises(ValueError, match="one shape"):
        detection.intention_events(trig[:, :, :3], want, 0.02)
    with pytest.raises(ValueError, match="dt > 0"):
        detection.intention_events(trig, want, 0.0)


def test_a_trigger_held_on_past_its_intention_is_its_tail_not_a_false_alarm():
    dt = 0.01
    want, trig = _timeline(), _timeline()
    want[20:40, 0] = True
    trig[25:95, 0] = True                  # a tank draining slowly: on from 0.25 s to 0.94 s
    trig[80:85, 2] = True                  # DoF 2 turns on, never meant
    out = detection.intention_events(trig, want, dt, grace_s=0.1)
    np.testing.assert_array_equal(out["false_alarm"], [False, False, True])
    trig[60, 0], trig[61:64, 0] = False, True     # off for one tick, then on again 0.2 s after the intention
    assert detection.intention_events(trig, want, dt, grace_s=0.1)["false_alarm"][0]
    np.testing.assert_array_equal(detection.onsets(trig)[:, 0].nonzero()[0], [25, 61])
