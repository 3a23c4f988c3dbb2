"""The Levenberg-Marquardt-like step (eq. 5) and the observability gate the LM laws share."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from core.servo.laws.base import Array


def levenberg_marquardt_rate(H: Array, g: Array, lam: float, mu: float) -> Array:
    """Eq. 5: q_dot = -lam (H + mu diag(H))^-1 g with H = J^T J and g = J^T e."""
    A = H.copy()
    A.flat[:: len(H) + 1] *= 1.0 + mu
    return np.asarray(-lam * np.linalg.solve(A, g), np.float64)


def inverse(H: Array) -> Array:
    """H^-1 for the small normal matrices here; the pseudo-inverse if H is singular."""
    try:
        return np.asarray(np.linalg.inv(H), np.float64)
    except np.linalg.LinAlgError:
        return np.asarray(np.linalg.pinv(H), np.float64)


def gauss_newton_estimate(H: Array, g: Array, noise_var: float) -> tuple[Array, Array, Array]:
    """(H^-1 g, its noise std sqrt(noise_var diag(H^-1)), H^-1)."""
    Hinv = inverse(H)
    return Hinv @ g, np.sqrt(np.maximum(np.diag(Hinv) * noise_var, 0.0)), Hinv


def observable_axes(H: Array, noise_var: float, gate: Array, H_inv: Array | None = None) -> NDArray[np.bool_]:
    """Axes whose estimate has a noise std below ``gate`` once the worse axes are held fixed.

    Drops the axis with the largest std / gate ratio and re-evaluates the rest, so an axis
    that is only ill-determined through its coupling to a dropped one (x through ry) stays.
    ``H_inv``: H^-1 if the caller has it already (saves the first inversion).
    """
    keep = np.ones(len(gate), bool)
    while keep.any():
        idx = np.flatnonzero(keep)
        inv = H_inv if H_inv is not None and keep.all() else inverse(H[np.ix_(idx, idx)])
        std = np.sqrt(np.maximum(np.diag(inv) * noise_var, 0.0))
        ratio = std / gate[idx]
        worst = int(np.argmax(ratio))
        if ratio[worst] <= 1.0:
            break
        keep[idx[worst]] = False
    return keep


def rotation_gate(gate: Array, noise_var: float, misfit_var: float) -> Array:
    """The observability gate with the rotations held to the fit's misfit as well as to the noise.

    While the image differs from the model by more than noise (heavy blur), rx, ry, rz are
    estimated from model error and their gate shrinks by sqrt(noise_var / misfit_var); the
    translations, which heavy blur still shows, keep the noise gate.
    """
    out = np.array(gate, float)
    if misfit_var > noise_var > 0:
        out[3:6] *= np.sqrt(noise_var / misfit_var)
    return out


def misfit_variance(ete: float, n: int, LtL: Array, Lte: Array, n_params: int = 6) -> float:
    """Per-pixel variance of the least-squares residual of e on L_I, (e.e - Lte^T LtL^-1 Lte) / (N - 6),
    from ``ete`` = e.e over the ``n`` feature pixels."""
    try:
        explained = float(Lte @ np.linalg.solve(LtL, Lte))
    except np.linalg.LinAlgError:
        explained = 0.0
    return max(ete - explained, 0.0) / max(n - n_params, 1)


def gated_rate(H: Array, g: Array, lam: float, mu: float, observable: NDArray[np.bool_]) -> Array:
    """Eq. 5 restricted to the ``observable`` axes; the others get zero rate."""
    if observable.all():
        return levenberg_marquardt_rate(H, g, lam, mu)
    q_dot = np.zeros(len(g))
    idx = np.flatnonzero(observable)
    if idx.size:
        q_dot[idx] = levenberg_marquardt_rate(H[np.ix_(idx, idx)], g[idx], lam, mu)
    return q_dot
