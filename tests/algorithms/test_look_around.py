"""The look-around's command over time: when it turns, and when it backs away."""

import numpy as np

from robotap.algorithms.look_around import SearchParams, search_command


def _commands(params: SearchParams, until_s: float = 12.0) -> tuple[np.ndarray, np.ndarray]:
    t = np.arange(0.0, until_s, 0.1)
    cmds = [search_command(float(x), params, 4) for x in t]
    return t, np.array([np.zeros(4) if c is None else c for c in cmds])


def test_it_stands_still_before_after_s_then_turns_and_backs_away_first():
    p = SearchParams(yaw_rate=0.4, after_s=1.0, rise_speed=0.05, rise_s=2.0)
    t, v = _commands(p)
    assert not v[t < 0.95].any()  # stands still for after_s
    assert (v[t > 1.05, 3] != 0).all()  # then turns about the optical axis
    rising = v[:, 2] < 0
    np.testing.assert_array_equal(t[rising] >= 0.95, True)
    assert np.isclose(t[rising].min(), 1.0) and t[rising].max() < 3.0 + 1e-9
    np.testing.assert_allclose(v[rising, 2], -0.05)


def test_a_delayed_rise_waits_for_the_first_sweep():
    sweep_s = (np.pi / 2) / 0.4
    p = SearchParams(yaw_rate=0.4, after_s=1.0, rise_speed=0.05, rise_s=2.0, rise_after_s=sweep_s)
    t, v = _commands(p)
    rising = t[v[:, 2] < 0]
    assert rising.min() >= 1.0 + sweep_s - 1e-9 and rising.max() < 1.0 + sweep_s + 2.0
    assert rising.size == 20  # 2 s at 10 Hz
    # The turn is the same as without the delay.
    _, v0 = _commands(SearchParams(yaw_rate=0.4, after_s=1.0, rise_speed=0.05, rise_s=2.0))
    np.testing.assert_array_equal(v[:, 3], v0[:, 3])


def test_no_rise_without_a_turn():
    _, v = _commands(SearchParams(yaw_rate=0.0, rise_speed=0.05, rise_s=2.0))
    assert not v.any()
