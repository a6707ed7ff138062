"""The rasterisation rules every backend shares (3DGS conventions), so the torch reference,
the numba kernels and the tests agree on what a pixel is made of."""

from __future__ import annotations

from services.renderer.camera import Camera

NEAR_PLANE_M = 0.01  # Gaussians with camera-frame z at or below this are culled
LOWPASS_PX2 = 0.3  # added to the projected 2D covariance (EWA low-pass, as in 3DGS)
SIGMA_CUT_SQ = 9.0  # a Gaussian reaches at most 3 sigma (Mahalanobis distance squared 9)
ALPHA_MAX = 0.99  # per-Gaussian alpha clamp
ALPHA_MIN = 1.0 / 255.0  # contributions below this are skipped
TRANSMITTANCE_MIN = 1e-4  # a pixel stops before its transmittance would fall below this
TILE = 16  # tile edge in pixels
# Pixel-box margin: boxes are conservative, the per-pixel tests decide (rounding-safe).
BOX_MARGIN_PX = 1e-3
# The Jacobian is evaluated at x/z, y/z clamped to 1.3x the half field of view beyond the
# image border (3DGS / gsplat), so far-off-screen Gaussians do not blow up.
FOV_CLAMP_MARGIN = 0.3


def jacobian_limits(camera: Camera) -> tuple[float, float, float, float]:
    """(x_neg, x_pos, y_neg, y_pos): x/z is clamped to [-x_neg, x_pos], y/z likewise."""
    tan_x = 0.5 * camera.width / camera.fx
    tan_y = 0.5 * camera.height / camera.fy
    return (
        (camera.cx + 0.5) / camera.fx + FOV_CLAMP_MARGIN * tan_x,
        (camera.width - 0.5 - camera.cx) / camera.fx + FOV_CLAMP_MARGIN * tan_x,
        (camera.cy + 0.5) / camera.fy + FOV_CLAMP_MARGIN * tan_y,
        (camera.height - 0.5 - camera.cy) / camera.fy + FOV_CLAMP_MARGIN * tan_y,
    )
