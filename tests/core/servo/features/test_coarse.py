"""Tests for core.servo.features.coarse: the coarse registration's correlation."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from core.servo.features import (
    coarse_match,
)
from tests.core.servo.scenes import H, W


@settings(max_examples=30, deadline=None)
@given(du=st.integers(-36, 36), dv=st.integers(-27, 27))
def test_coarse_match_finds_the_shift_between_two_views_of_one_scene(wide_scene, du, dv):
    """current(v, u) = reference(v + dv, u + du), both cut from one scene: the shift is found
    exactly, to 45 % of each side, and the correlation at it is the peak's."""
    h, w = H // 4, W // 4  # 60 x 80, as the servo's 8x-downsampled 62 x 82 frames; 45 %: 27, 36 px
    v0, u0 = H // 2, W // 2
    reference = wide_scene[v0 : v0 + h, u0 : u0 + w]
    current = wide_scene[v0 + dv : v0 + dv + h, u0 + du : u0 + du + w]
    match = coarse_match(current, reference, candidate=(du, dv))
    assert (match.du, match.dv) == (du, dv)
    assert match.candidate_score == pytest.approx(match.score) and match.score > 0.99


def test_coarse_match_scores_a_wrong_candidate_lower_and_refuses_mismatched_images(wide_scene):
    reference = wide_scene[:60, :80]
    current = wide_scene[10:70, 20:100]
    match = coarse_match(current, reference, candidate=(0, 0))
    assert (match.du, match.dv) == (20, 10) and match.candidate_score < match.score - 0.2
    assert coarse_match(current, reference, candidate=(500, 0)).candidate_score == -1.0  # beyond the search
    with pytest.raises(ValueError, match="one shape"):
        coarse_match(current, reference[:, :-1])
