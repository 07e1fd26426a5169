"""The contact guard: below the guard nothing changes; above it the push along the contact
force goes, a back-off along it comes, sideways motion and rotation stay."""

from __future__ import annotations

import numpy as np
import pytest

from robotap.algorithms.contact_guard import guard_contact


def test_below_the_guard_or_off_the_twist_is_untouched():
    twist = np.array([0.01, -0.02, 0.05, 0.1])
    for force, guard in (([0, 0, 9.9], 10.0), ([0, 0, 50.0], 0.0)):
        out, guarded = guard_contact(twist, np.array(force), guard, 0.002)
        assert not guarded and np.array_equal(out, twist)


def test_pressing_down_stops_the_descent_and_backs_off_keeping_the_rest():
    # Pressing 15 N onto the table (+z) while the servo still descends at 5 cm/s.
    out, guarded = guard_contact(np.array([0.01, -0.02, 0.05, 0.1]), np.array([0, 0, 15.0]),
                                 10.0, 0.002)
    assert guarded
    np.testing.assert_allclose(out, [0.01, -0.02, -0.002 * 5.0, 0.1])


def test_moving_away_from_the_contact_is_kept():
    out, guarded = guard_contact(np.array([0.0, 0.0, -0.03, 0.0]), np.array([0, 0, 12.0]),
                                 10.0, 0.0)
    assert guarded
    np.testing.assert_allclose(out, [0.0, 0.0, -0.03, 0.0])


def test_a_sideways_contact_removes_only_the_push_into_it():
    # A finger against a block's side along +y: the y push goes, x and z stay.
    out, _ = guard_contact(np.array([0.02, 0.04, 0.01, 0.0, 0.0, 0.2]), np.array([0, 20.0, 0]),
                           10.0, 0.001)
    np.testing.assert_allclose(out, [0.02, -0.01, 0.01, 0.0, 0.0, 0.2])


@pytest.mark.parametrize("force", [[np.nan, 0, 0], [np.inf, 0, 0]])
def test_a_broken_reading_is_no_contact(force):
    twist = np.array([0.0, 0.0, 0.01, 0.0])
    out, guarded = guard_contact(twist, np.array(force), 10.0, 0.002)
    assert not guarded and np.array_equal(out, twist)
