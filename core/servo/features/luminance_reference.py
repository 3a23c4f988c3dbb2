"""The desired luminance feature as the loop uses it: I* (eq. 6) at the blur the defocus-aware
reference needs (eq. 13), with L_I's normal equations precomputed as moments."""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

from core.blur import gaussian_blur
from core.servo.features.coarse import COARSE_FACTOR, coarse_match
from core.servo.features.defocus_terms import DefocusPlane, defocus_interaction, defocus_laplacian, plane_depth_rates
from core.servo.features.gradient import crop, feature_gradient, saturated
from core.servo.features.luminance import (
    InteractionMode,
    Intrinsics,
    LuminanceFeature,
    LuminanceMoments,
    gram,
    luminance_interaction,
)


class PhotometricFeature:
    """Image intensity feature s = I (eq. 6): error e_I = I - I* and interaction matrix L_I (eq. 12).

    ``mode`` picks the image whose gradient builds L_I: the desired one (computed once, as in
    ViSP's LM example), the current one, or their mean (ViSP's MEAN). ``light_compensation``
    rescales the current image by mean(I*)/mean(I) before the error, cancelling a global
    light-level change (our addition; the paper's law has none).
    """

    def __init__(
        self,
        desired: NDArray,
        intrinsics: Intrinsics,
        border: int = 10,
        mode: InteractionMode = "desired",
        light_compensation: bool = False,
    ):
        if mode not in ("desired", "current", "mean"):
            raise ValueError(f"interaction mode must be desired, current or mean, not {mode!r}")
        self.intrinsics, self.base_border, self.mode = intrinsics, border, mode
        self.border = border
        self.light_compensation = light_compensation
        self.sharp_desired = np.asarray(desired, np.float32)
        self.blur_px = self.smoothing_px = self.sigma_px = 0.0
        self.reference_version = 0
        """Counts rebuilds of the reference: errors at different scales are not comparable."""
        self.defocus_plane: DefocusPlane | None = None
        self._laplacian_source: NDArray[np.float32] | None = None
        self._z_response: NDArray[np.float32] | None = None
        self._z_response_Lte: tuple[int, NDArray[np.float64]] | None = None
        self._coarse_reference: tuple[int, NDArray[np.float32]] | None = None
        self._wobble_source: NDArray[np.float32] | None = None
        self._wobble_m = 0.0
        self._wobble: tuple | None = None
        """(B^T, L^T B, B^T B, L^T A, B^T A): see :meth:`_wobble_terms`."""
        self._rebuild(0.0, 0.0)

    def set_z_response(self, response: NDArray | None) -> None:
        """The image's measured change per metre of stage z at the reference (full frame, grey
        per m), or None. See :attr:`z_response_Lte`."""
        self._z_response = None if response is None else np.asarray(response, np.float32)
        self._z_response_Lte = None

    @property
    def z_response_Lte(self) -> NDArray[np.float64] | None:
        """L^T of the measured z response, in the desired mode against I* itself (else None).

        The hybrid law takes the known z offset's share out of L^T e before its 5-axis solve
        (:meth:`core.servo.laws.hybrid.HybridLaw.compute`). L_I's vz column predicts that share
        only roughly on the die's pixel-scale texture, so the rest of the focus dither would leak
        into x, y and the tilts, alternating with it, for the refinement phase to average out."""
        if self._z_response is None or self.mode != "desired" or self.blur_px != 0.0:
            return None
        if self._z_response_Lte is None or self._z_response_Lte[0] != self.reference_version:
            r = np.ascontiguousarray(crop(self._z_response, self.border)).ravel()
            self._z_response_Lte = (self.reference_version, self._moments.Lte(r))
        return self._z_response_Lte[1]

    def set_defocus_plane(self, plane: DefocusPlane | None, laplacian_source: NDArray | None = None) -> None:
        """Model the reference's own defocus in L_I (:func:`defocus_interaction`), or not (None).

        For a tilted target, whose I* is blurred unevenly, L_I of eq. 12 alone sees z and the
        tilt only through the image scale and keystone, which a microscope barely shows; the
        change of each pixel's blur is far larger. Applies while the reference is I* itself
        (no added blur or smoothing). ``laplacian_source``: other frames of the reference
        scene for the Laplacian. Its centre tap correlates I*'s own noise with e = I - I*, which
        biases the law's fixed point; frames with independent noise do not.
        """
        self.defocus_plane = plane
        self._laplacian_source = None if laplacian_source is None else np.asarray(laplacian_source, np.float32)
        self._rebuild(self.sigma_px, self.smoothing_px)

    def set_blur(self, sigma_px: float, smoothing_px: float = 0.0) -> None:
        """Compare against I* * f_sigma (eq. 13) instead of I*: the defocus-aware reference.

        With the desired image blurred as much as the current one is, e_I measures the
        misalignment alone and L_I is built from gradients of the same scale, which widens the
        basin while the die is far from focus. ``smoothing_px`` blurs both images further, for
        a coarse-to-fine start when the die starts sharp but far off. Rebuilt only when the
        blur moves by > 10 %.
        """
        sigma_px = 0.0 if sigma_px < 0.3 else float(sigma_px)
        smoothing_px = 0.0 if smoothing_px < 0.3 else float(smoothing_px)
        total = float(np.hypot(sigma_px, smoothing_px))
        if smoothing_px == self.smoothing_px and abs(total - self.blur_px) <= max(0.1 * self.blur_px, 0.15):
            return
        self._rebuild(sigma_px, smoothing_px)

    def _rebuild(self, sigma_px: float, smoothing_px: float) -> None:
        """The reference at blur hypot(sigma, smoothing): I* blurred, its moments and L_I."""
        sigma_px = 0.0 if sigma_px < 0.3 else float(sigma_px)
        smoothing_px = 0.0 if smoothing_px < 0.3 else float(smoothing_px)
        total = float(np.hypot(sigma_px, smoothing_px))
        self.blur_px, self.smoothing_px, self.sigma_px = total, smoothing_px, sigma_px
        self.reference_version += 1
        # Within ~2 sigma of the frame edge the blurred reference lacks the scene outside the
        # view that defocus blurs into the current image: leave that band out of the feature.
        # (The smoothing treats both images alike, edges included.)
        h, w = self.sharp_desired.shape
        self.border = min(max(self.base_border, int(np.ceil(2.0 * sigma_px))), min(h, w) // 2 - 16)
        self.desired = gaussian_blur(self.sharp_desired, total)
        self._desired_roi = np.ascontiguousarray(crop(self.desired, self.border)).ravel()
        self._desired_mean = float(self._desired_roi.mean())
        self._moments = LuminanceMoments(*feature_gradient(self.desired, self.border), self.intrinsics, self.border)
        self._L_desired: NDArray[np.float32] | None = None
        self._defocus_L: NDArray[np.float32] | None = None
        self._LtL = self._moments.LtL
        if self.defocus_plane is not None and total == 0.0:
            source = self.desired if self._laplacian_source is None else self._laplacian_source
            self._defocus_L = defocus_interaction(source, self.defocus_plane, self.intrinsics, self.border)
            self._LtL = gram(self.L_desired)

    @property
    def L_desired(self) -> NDArray[np.float32]:
        """L_I (N x 6) of the reference, built on first use (the desired mode needs only its
        moments), with the defocus term when one is modelled."""
        if self._L_desired is None:
            m = self._moments
            self._L_desired = luminance_interaction(m.gu, m.gv, self.intrinsics, self.border, cropped=True)
            if self._defocus_L is not None:
                self._L_desired += self._defocus_L
        return self._L_desired

    @property
    def size(self) -> int:
        return self._desired_roi.size

    def _gain(self, roi: NDArray) -> tuple[float, bool]:
        """(light gain of the current feature pixels over the reference's, any pixel saturated?)

        The gain is the ratio of mean grey levels over pixels that are not clipped at 255
        (clipped pixels would bias it); 1 without light compensation.
        """
        clipped = saturated(roi)
        if not self.light_compensation:
            return 1.0, clipped
        if not clipped:
            return cv2.mean(roi)[0] / max(self._desired_mean, 1e-6), False
        lit = (roi < 255).astype(np.uint8)
        if not lit.any():
            return 1.0, True
        return cv2.mean(roi, lit)[0] / max(cv2.mean(crop(self.desired, self.border), lit)[0], 1e-6), True

    def light_gain(self, image: NDArray) -> float:
        """The light gain the error divides the current ``image`` by (1 without light compensation)."""
        return self._gain(crop(np.asarray(image), self.border))[0]

    def compensated(self, image: NDArray) -> NDArray[np.float32]:
        """The current image as float, smoothed as the reference is, light-compensated when enabled."""
        img = np.asarray(image, np.float32)
        if self.smoothing_px > 0:
            img = gaussian_blur(img, self.smoothing_px)
        if not self.light_compensation:
            return img
        gain, _ = self._gain(crop(img, self.border))
        return img * np.float32(1.0 / max(gain, 1e-6))

    def error(self, image: NDArray) -> NDArray[np.float32]:
        """e_I = I - I* over the feature pixels (eq. 6), grey levels.

        Pixels saturated in the current image (255) carry no photometric information and get
        e = 0, so a brighter light does not bias the pose through clipped highlights.
        """
        b = self.border
        current = image  # uint8 and unsmoothed: e = I / gain - I* straight from the 8-bit pixels
        if self.smoothing_px > 0 or image.dtype != np.uint8:
            current = np.asarray(image, np.float32)
            if self.smoothing_px > 0:
                current = gaussian_blur(current, self.smoothing_px)
        roi = crop(current, b)
        gain, _ = self._gain(roi)
        desired = self._desired_roi.reshape(roi.shape)
        e = cv2.addWeighted(roi, 1.0 / max(gain, 1e-6), desired, -1.0, 0.0, dtype=cv2.CV_32F).ravel()
        if image.dtype == np.uint8 and saturated(raw := crop(image, b)):
            e[raw.ravel() == 255] = 0.0
        return e

    def coarse_registration(self, image: NDArray, candidate_m: tuple[float, float]) -> tuple[NDArray, float, float]:
        """(offset, score, candidate score): the die's camera-frame (x, y) offset from the
        reference (m, at the focal plane) by :func:`coarse_match` on both images
        area-downsampled by :data:`COARSE_FACTOR` (the current one smoothed as the reference
        is: 8 px resolution, the whole view's reach), the correlation there, and at the offset
        ``candidate_m`` (m)."""
        f = 1.0 / COARSE_FACTOR
        if self._coarse_reference is None or self._coarse_reference[0] != self.reference_version:
            small = cv2.resize(self.desired, None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
            self._coarse_reference = (self.reference_version, small)
        current = cv2.resize(np.asarray(image, np.float32), None, fx=f, fy=f, interpolation=cv2.INTER_AREA)
        if self.smoothing_px > 0:
            current = gaussian_blur(current, self.smoothing_px * f)
        cell_m = COARSE_FACTOR * self.intrinsics.depth_m / self.intrinsics.px
        # An offset +x of the die shows as current(u) = reference(u - x / pixel): du = -x / cell.
        match = coarse_match(current, self._coarse_reference[1], (-candidate_m[0] / cell_m, -candidate_m[1] / cell_m))
        return np.array([-match.du * cell_m, -match.dv * cell_m]), match.score, match.candidate_score

    def set_wobble_source(self, frames_mean: NDArray | None, m_px_per_m: float = 0.0) -> None:
        """Frames of the (level, in-focus) reference scene for the focus-wobble term (our
        addition, :meth:`wobble_normal_equations`) and m of eq. 15, or None. Like
        :meth:`set_defocus_plane`'s, they are grabbed apart from I*, so that I*'s own noise does
        not enter the Laplacian."""
        self._wobble_source = None if frames_mean is None else np.asarray(frames_mean, np.float32)
        self._wobble_m = float(m_px_per_m)
        self._wobble = None
        if self.blur_px == 0.0:
            self._wobble_terms()  # now, at teaching, not as a pause mid-trial

    def _wobble_terms(self) -> tuple | None:
        """(B^T, L^T B, B^T B, L^T A, B^T A) for the reference as it is (sharp, desired mode), else
        None. A = m^2 Laplacian(I) (:func:`defocus_laplacian`) and B = A dZ/dt (N x 6), the
        defocus term of L_I (:func:`defocus_interaction`) per metre of a level die's offset."""
        if (
            self._wobble_source is None
            or self.mode != "desired"
            or self.blur_px != 0.0
            or self.defocus_plane is not None
        ):
            return None
        if self._wobble is None:  # at blur 0 the reference is always I* itself: built once
            k = self.intrinsics
            level = DefocusPlane((0.0, 0.0, 1.0), k.depth_m, k.depth_m, self._wobble_m)
            _, rates = plane_depth_rates(level, k, self.border, self._wobble_source.shape)
            A = defocus_laplacian(self._wobble_source, self._wobble_m, self.border)
            B = (A[:, None] * rates).astype(np.float32)
            L = np.asarray(self.L_desired, np.float64)
            B64 = B.astype(np.float64)
            # B transposed: B^T e as six contiguous dot products, faster than e @ B.
            self._wobble = (np.ascontiguousarray(B.T), L.T @ B64, gram(B), L.T @ A, B64.T @ A)
        return self._wobble

    def wobble_Lte(self, e: NDArray[np.float32]) -> NDArray[np.float64] | None:
        """B^T e for the focus-wobble term (:meth:`wobble_normal_equations`), or None where the
        reference is blurred, smoothed or tilted (or no source frames were given)."""
        terms = self._wobble_terms()
        return None if terms is None else (terms[0] @ e).astype(np.float64)

    def wobble_normal_equations(
        self, LtL: NDArray, Lte: NDArray, Bte: NDArray, offset_m: float
    ) -> tuple[NDArray, NDArray]:
        """L^T L and L^T e of L = L_I + offset B, the level die ``offset_m`` from focus (m, along
        the optical axis; eqs. 13-15's blur, beyond the paper).

        At focus a tilt changes the blur only at second order, and at a far perspective centre
        the image barely shows it (keystone ~ tilt x h / Z). But offset from focus by the
        dither, a tilt theta blurs one side of the view and sharpens the other: the blur
        variance m^2 (offset + theta x)^2 has the cross term 2 m^2 offset theta x, first order
        in theta and flipping with the dither, which B carries and L_I alone misreads.

        The offset's own blur, (offset^2 / 2) A by the heat equation, is taken out of e, since
        B^T of it flips with the dither too."""
        terms = self._wobble_terms()
        assert terms is not None, "the wobble term needs the reference's source frames (set_wobble_source)"
        _, cross, BtB, LtA, BtA = terms
        d = offset_m
        LtL = LtL + d * (cross + cross.T) + d**2 * BtB
        return LtL, Lte + d * Bte - 0.5 * d**2 * (LtA + d * BtA)

    def interaction_matrix(self, image: NDArray | None = None) -> NDArray[np.float32]:
        """L_I (N x 6) for the configured mode; ``image`` is needed for current / mean."""
        if self.mode == "desired":
            return self.L_desired
        if image is None:
            raise ValueError(f"interaction mode {self.mode!r} needs the current image")
        L = LuminanceFeature.build_from(self.compensated(image), self.intrinsics, self.border).interaction()
        if self._defocus_L is not None:
            L += self._defocus_L  # the reference's defocus, for want of the current image's
        return L if self.mode == "current" else 0.5 * (L + self.L_desired)

    def normal_equations(self, image: NDArray, e: NDArray[np.float32]) -> tuple[NDArray, NDArray]:
        """(L^T L, L^T e) in float64, 6x6 and 6: all the control law needs of L_I."""
        if self.mode == "desired":
            Lte = self._moments.Lte(e)
            if self._defocus_L is not None:
                Lte = Lte + (e @ self._defocus_L).astype(np.float64)
            return self._LtL, Lte
        L = self.interaction_matrix(image)
        return gram(L), (e @ L).astype(np.float64)
