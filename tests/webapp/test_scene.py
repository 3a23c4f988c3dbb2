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
