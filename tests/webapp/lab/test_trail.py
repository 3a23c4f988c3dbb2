"""The trail: views handed out stay as they were while the trail grows or a new trial starts."""

from __future__ import annotations

import numpy as np

from webapp.lab.trail import Trail


def test_views_stay_valid_as_the_trail_grows_and_restarts():
    trail = Trail()
    points = [np.array([i, 2.0 * i, 3.0 * i]) for i in range(300)]
    first = trail.update(points[:2], trial_id=1)
    grown = trail.update(points, trial_id=1)  # past the first buffer
    assert first.shape == (2, 3) and not first.flags.writeable
    np.testing.assert_array_equal(grown, np.array(points))
    np.testing.assert_array_equal(first, np.array(points[:2]))
    other = trail.update(points[:1], trial_id=2)
    assert other.shape == (1, 3)
    np.testing.assert_array_equal(grown[:2], np.array(points[:2]))
