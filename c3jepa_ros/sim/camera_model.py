"""Underwater camera model applied to MuJoCo renders: attenuation with range, backscatter, noise.

Per pixel with range ``d`` (metres along the ray, from the depth buffer) and clean colour
``J`` in [0, 1]:  ``I = J * exp(-beta * d) + B_inf * (1 - exp(-beta * d)) + n``,
``n ~ N(0, noise_std^2)`` per channel, clipped to [0, 1]. ``beta`` is the per-channel
attenuation coefficient in 1/m, RGB order; the paper's configuration is (0.3, 0.3, 0.09)
with noise std 0.02 (Sec. IV-A). Backscatter (the ``B_inf`` veiling term) is optional and
off by default, which reproduces the paper's attenuation/noise model exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CameraModel:
    attenuation: tuple[float, float, float] = (0.3, 0.3, 0.09)  # 1/m, RGB
    noise_std: float = 0.02  # on [0, 1] intensities
    backscatter: bool = False
    veil_rgb: tuple[float, float, float] = (0.03, 0.16, 0.22)  # B_inf, water colour at infinity

    def __post_init__(self) -> None:
        if len(self.attenuation) != 3 or min(self.attenuation) < 0:
            raise ValueError(f"attenuation must be 3 non-negative coefficients, got {self.attenuation}")
        if self.noise_std < 0:
            raise ValueError(f"noise_std must be >= 0, got {self.noise_std}")

    def apply(self, rgb: np.ndarray, range_m: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """Degrade a clean render. ``rgb`` uint8 [H, W, 3], ``range_m`` float [H, W] -> uint8 [H, W, 3]."""
        if rgb.shape[:2] != range_m.shape:
            raise ValueError(f"rgb {rgb.shape} and range {range_m.shape} sizes differ")
        beta = np.asarray(self.attenuation, np.float32)  # [3]
        trans = np.exp(-range_m.astype(np.float32)[..., None] * beta)  # [H, W, 3]
        out = rgb.astype(np.float32) * (trans / 255.0)  # [H, W, 3]
        if self.backscatter:
            out += np.asarray(self.veil_rgb, np.float32) * (1.0 - trans)
        if self.noise_std > 0 and rng is not None:
            out += rng.standard_normal(out.shape, dtype=np.float32) * np.float32(self.noise_std)
        return (np.clip(out, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)  # [H, W, 3]


def ray_length_factor(height: int, width: int, fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    """Range / z-depth per pixel for a pinhole camera: sqrt(1 + x^2 + y^2), float32 [H, W]."""
    u = (np.arange(width, dtype=np.float32) - cx) / fx  # [W]
    v = (np.arange(height, dtype=np.float32) - cy) / fy  # [H]
    return np.sqrt(1.0 + u[None, :] ** 2 + v[:, None] ** 2).astype(np.float32)  # [H, W]
