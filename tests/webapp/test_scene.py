"""The scene's frames: the gizmo's die pose and the stage pose convert both ways."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-1.0, 1.0), min_size=6, max_size=6))
def test_gizmo_pose_round_trip(fractions):
    from core.hardware.stage import HexapodGeometry, StageLimits
    from webapp.scene import die_transform, stage_pose_from_die

    class Statics:  # what die_transform / stage_pose_from_die read
        geometry = HexapodGeometry()
        T_PD = np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.5e-3], [0, 0, 0, 1.0]])

    q = np.array(fractions) * np.array(StageLimits().upper)
    assert np.allclose(stage_pose_from_die(Statics, die_transform(Statics, q)), q, atol=1e-12)


def test_the_ghost_outline_has_the_twelve_edges_of_its_box():
    from webapp.scene import box_edges

    size = np.array([10e-3, 5e-3, 0.5e-3])
    edges = box_edges(-size / 2, size / 2).astype(float)
    d = np.abs(edges[:, 1] - edges[:, 0])
    assert edges.shape == (12, 2, 3)
    for axis in range(3):  # four edges along each axis, each as long as the box is on it
        along = d[:, axis] > 0
        assert along.sum() == 4 and np.allclose(d[along, axis], size[axis]) and np.allclose(d[along][:, np.arange(3) != axis], 0)
    assert len({tuple(sorted(map(tuple, e.round(9)))) for e in edges}) == 12
