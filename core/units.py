"""Unit factors: SI inside (m, rad); µm and degrees only at the edges."""

from __future__ import annotations

import math

import numpy as np

UM, DEG = 1e-6, math.pi / 180.0
POSE_UNITS = np.array([UM, UM, UM, DEG, DEG, DEG])
"""Multiply an (µm, µm, µm, deg, deg, deg) vector by this to get SI (m, rad)."""
