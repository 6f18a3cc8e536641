"""The simulated endoscope camera: the true anatomy, looking unlike the virtual bronchoscopy.

It renders the same kind of ray cast as :mod:`app.pipeline.render` but with its own appearance
so that perception faces a domain gap as on a real patient: a red-pink mucosa with a procedural
3-D texture (mottling and vessel-like bands), smooth (Phong) shading, sharp specular highlights,
vignetting, barrel lens distortion, slowly drifting exposure (auto-gain), sensor noise, and
motion blur along the image when the tip moves fast.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from app.pipeline.render import CameraModel, EndoscopeRenderer

__all__ = ["CameraAppearance", "SimCameraCore"]


@dataclass(frozen=True)
class CameraAppearance:
    colour: tuple[float, float, float] = (0.93, 0.42, 0.36)
    texture_contrast: float = 0.18
    specular: float = 0.9
    shininess: float = 128.0  # rounded to a power of two
    light_mm: float = 30.0
    vignetting: float = 0.55
    distortion_k1: float = -0.18
    noise_sigma: float = 0.02
    exposure_drift: float = 0.15
    blur_speed_mm_s: float = 6.0


def _texture(p: NDArray, waves: NDArray, phases: NDArray) -> NDArray:
    """Mottling in about [-1, 1] at (N, 3) points: a sum of plane waves of random directions."""
    return np.sin(p @ waves.T + phases).mean(axis=1) * 1.7


class SimCameraCore:
    """Renders camera frames of the true anatomy (private to the simulator)."""

    def __init__(self, vertices_ct: NDArray, faces: NDArray, rng: np.random.Generator, *,
                 camera: CameraModel | None = None,
                 appearance: CameraAppearance | None = None) -> None:
        self.camera = camera or CameraModel()
        self.appearance = appearance or CameraAppearance()
        self._renderer = EndoscopeRenderer(vertices_ct, faces, camera=self.camera, smooth=True)
        self._rng = rng
        # texture: plane waves of 0.8-2.5 mm wavelength; vessels: thin bands of a slower pattern
        dirs = rng.normal(size=(4, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        self._waves = (dirs * (2 * np.pi / rng.uniform(0.8, 2.5, (4, 1)))).astype(np.float32)
        self._phases = rng.uniform(0, 2 * np.pi, 4).astype(np.float32)
        vdirs = rng.normal(size=(3, 3))
        vdirs /= np.linalg.norm(vdirs, axis=1, keepdims=True)
        self._vessel_waves = (vdirs * (2 * np.pi / rng.uniform(6.0, 12.0, (3, 1)))
                              ).astype(np.float32)
        self._gain_phase = float(rng.uniform(0, 2 * np.pi))
        cam = self.camera
        k = cam.K
        u, v = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
        xn, yn = (u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1]
        r2 = xn**2 + yn**2
        # barrel distortion: the output pixel (u, v) shows the undistorted point at radius r / s
        s = 1 + self.appearance.distortion_k1 * r2
        src_r = np.clip(np.rint(yn / s * k[1, 1] + k[1, 2]), 0, cam.height - 1).astype(np.int64)
        src_c = np.clip(np.rint(xn / s * k[0, 0] + k[0, 2]), 0, cam.width - 1).astype(np.int64)
        self._remap = (src_r * cam.width + src_c).ravel()  # nearest-pixel lens distortion
        rmax2 = r2.max()
        self._vignette = (1.0 - self.appearance.vignetting * (r2 / rmax2) ** 1.5)[..., None]
        self._vignette = self._vignette.astype(np.float32)
        self._shine_squarings = max(int(round(math.log2(max(self.appearance.shininess, 1.0)))), 0)
        # sensor noise: a bank of frames, one drawn per image (cheaper than fresh noise each time)
        self._noise_bank = (rng.standard_normal((8, cam.height, cam.width, 3), dtype=np.float32)
                            * np.float32(self.appearance.noise_sigma))

    def render(self, ct_T_cam: NDArray, t_s: float, speed_mm_s: float = 0.0) -> NDArray[np.uint8]:
        """One frame (H, W, 3) uint8 from pose ``ct_T_cam`` at time ``t_s``."""
        a = self.appearance
        cam = self.camera
        dist, prim, normals, dirs = self._renderer._cast(ct_T_cam)  # dirs used at once
        hit = prim >= 0
        d = dist[hit]
        n, v = normals[hit], dirs[hit]
        cos_i = np.abs((n * v).sum(axis=1))
        falloff = 1.0 / (1.0 + (d * np.float32(1.0 / a.light_mm)) ** 2)
        highlight = cos_i.copy()
        for _ in range(self._shine_squarings):  # cos^(2^k): sharp specular highlight
            highlight *= highlight
        p = np.asarray(ct_T_cam, dtype=np.float32)[:3, 3] + d[:, None] * v
        tex = _texture(p, self._waves, self._phases)
        vessel = np.abs(np.sin(p @ self._vessel_waves.T).sum(axis=1)) < 0.07
        base = np.asarray(a.colour, dtype=np.float32) * (1 + a.texture_contrast * tex)[:, None]
        base[vessel] *= np.array([0.8, 0.5, 0.5], dtype=np.float32)
        gain = np.float32(2.0 * (1 + a.exposure_drift * math.sin(0.7 * t_s + self._gain_phase)))
        lit = np.zeros((cam.height * cam.width, 3), dtype=np.float32)
        lit[hit] = (base * ((0.03 + cos_i * falloff) * gain)[:, None]
                    + (a.specular * gain * highlight * falloff)[:, None])
        img = lit[self._remap].reshape(cam.height, cam.width, 3)
        img *= self._vignette
        if speed_mm_s > a.blur_speed_mm_s:
            k = int(min(1 + speed_mm_s / a.blur_speed_mm_s, 5))
            img = ndimage.uniform_filter1d(img, size=k, axis=0)
        img += self._noise_bank[int(self._rng.integers(len(self._noise_bank)))]
        return (np.clip(img, 0.0, 1.0) * 255).astype(np.uint8)
