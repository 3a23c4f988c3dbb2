"""Near a tilted target z passes from G to intensity, and back far from it (with hysteresis).

A target tilted so that its view's corners blur by more than ``TILTED_TARGET_BLUR_PX`` is in
focus only along a band: G peaks where the most textured band is sharpest, not at the desired
z. Once G's blur estimate is below ``below_px`` the 6-DoF intensity law (whose L_I then models
each pixel's blur) drives z and the tilt; above ``above_px`` G takes z back.
"""

from __future__ import annotations

from dataclasses import dataclass

TILTED_TARGET_BLUR_PX = 0.1
"""A desired pose whose view blurs by more than this at its corners (px, eq. 15) is 'tilted'."""


@dataclass
class TiltedTargetHandover:
    target_blur_px: float
    """The desired image's largest defocus blur (px): m times the view's depth spread."""
    below_px: float = 1.0
    above_px: float = 4.0
    handed_over: bool = False

    @property
    def tilted(self) -> bool:
        return self.target_blur_px > TILTED_TARGET_BLUR_PX

    def focus_drives_z(self, sigma_px: float) -> bool:
        """Whether G drives z this iteration, given G's blur estimate ``sigma_px``."""
        if not self.tilted:
            return True
        if sigma_px < self.below_px:
            self.handed_over = True
        elif sigma_px > self.above_px:
            self.handed_over = False
        return not self.handed_over
