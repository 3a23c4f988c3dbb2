"""Random least-squares problems and kinematics the law tests share."""


from __future__ import annotations

import numpy as np
from hypothesis import settings
from hypothesis import strategies as st

from core.geometry import rotation_from_angles
from core.hardware.stage import HexapodGeometry, StageLimits
from core.servo.laws import (
    Kinematics,
    LawInput,
    ZCommand,
)

SETTINGS = settings(derandomize=True, deadline=None, max_examples=40)


MAX_RATE = np.array(StageLimits().max_speed)


def _random_problem(seed, n=200):
    rng = np.random.default_rng(seed)
    J = rng.standard_normal((n, 6)) * np.array([1.0, 2.0, 0.5, 30.0, 10.0, 3.0])
    e = rng.standard_normal(n)
    return J, e


# ----------------------------------------------------------------------------------------
# eq. 5
# ----------------------------------------------------------------------------------------


rate6 = st.tuples(*[st.floats(-1.0, 1.0)] * 6).map(np.array)


limits6 = st.tuples(*[st.floats(1e-3, 1.0)] * 6).map(np.array)


GATE = np.array([50e-6] * 3 + [1e-3] * 3)


def _random_kinematics(seed):
    rng = np.random.default_rng(seed)
    q = np.r_[rng.uniform(-1e-3, 1e-3, 3), rng.uniform(-0.1, 0.1, 3)]
    J_n = HexapodGeometry().pose_rate_jacobian(q)
    R_cF = np.diag([1.0, -1.0, -1.0]) @ rotation_from_angles(
        rng.uniform(-0.05, 0.05, 3)
    )
    return Kinematics.at(
        R_cF, rng.uniform(-0.01, 0.1, 3), J_n, np.array([0.0, 0.0, 0.1])
    )


def _law_inputs(seed):
    kin = _random_kinematics(seed)
    rng = np.random.default_rng(30 + seed)
    L = rng.standard_normal((2000, 6)) * np.array([1e4, 1e4, 1e2, 1e3, 1e3, 1e2])
    e = rng.standard_normal(2000)
    return kin, L.T @ L, L.T @ e


def hybrid(
    law,
    kin,
    LtL,
    Lte,
    offset,
    limit,
    k,
    noise,
    z_known_m=None,
    z_response_Lte=None,
    xy_coarse_m=None,
):
    """The hybrid law on one iteration's inputs, z's command spelt out."""
    return law.compute(
        LawInput(
            kin,
            LtL,
            Lte,
            k,
            noise,
            z=ZCommand(offset, limit, z_known_m, z_response_Lte),
            xy_offset_m=xy_coarse_m,
        )
    )
