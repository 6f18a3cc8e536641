"""Domain randomisation of rendered endoluminal frames (private to :mod:`.dataset`).

The virtual bronchoscopy renderer draws a plain, evenly coloured tube. A network trained only on
that meets a very different picture on a real patient (and on the simulator's camera, which is
built to differ). Each training frame therefore gets its own appearance, drawn from the frame's
generator in a fixed order so that a seed reproduces it:

1. shading (through the renderer's :class:`~app.pipeline.render.Shading`): mucosa colour,
   ambient, diffuse, specular strength and sharpness, light falloff distance, exposure;
2. a surface-anchored mucosa texture: mottling from random 3-D plane waves at the hit points
   (0.6-8 mm wavelengths, log-uniform, so fine sub-millimetre detail is as common as coarse
   blotches) and thin darker vessel-like bands of random width and darkness;
3. barrel lens distortion (:class:`LensDistortion`), applied with ``cv2.remap``; the labels'
   pixels are distorted the same way;
4. vignetting, white balance and saturation, exposure (a fixed gain or an auto-gain to a target
   brightness) and gamma;
5. Gaussian or motion blur, signal-dependent sensor noise, occasional JPEG compression.

All of it is numpy / OpenCV on the (H, W) image: a few milliseconds per 224 x 224 frame.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import cv2
import numpy as np
from numpy.typing import NDArray

from app.pipeline.render import CameraModel, Shading

__all__ = ["AppearanceConfig", "LensDistortion", "draw_shading", "randomise_image"]

Range = tuple[float, float]


@dataclass(frozen=True)
class AppearanceConfig:
    """Ranges (uniform draws) of the per-frame appearance; ``enabled=False`` keeps the plain render.

    Colours and intensities are in 0-1 units of the image; probabilities are per frame.
    """

    enabled: bool = True
    colour_r: Range = (0.78, 0.98)
    green_over_red: Range = (0.38, 0.66)  # mucosa from red to salmon and pale pink
    blue_over_green: Range = (0.8, 1.1)
    ambient: Range = (0.02, 0.10)
    diffuse: Range = (0.8, 1.2)
    specular: Range = (0.05, 0.9)
    shininess_log2: tuple[int, int] = (3, 7)  # 8 .. 128
    light_mm: Range = (12.0, 45.0)
    exposure: Range = (1.0, 2.4)
    texture_contrast: Range = (0.0, 0.3)
    #: drawn log-uniformly per wave. Fine mottling matters: with 1.5-8 mm only, a network met
    #: the simulator camera's 0.8-2.5 mm texture as unseen, and its reference points erred
    #: 6.1 mm against 4.6 mm on the same poses without that texture (bench notes, README).
    texture_wavelength_mm: Range = (0.6, 8.0)
    vessel_probability: float = 0.6
    vessel_width: Range = (0.03, 0.09)  # band half-width, in units of the summed-sine pattern
    vessel_darkness: Range = (0.3, 0.55)  # 0: invisible; the band's colour is scaled by
    #                                        1 - darkness * (0.3, 1.0, 0.9) (red kept most)
    lens_k1: Range = (-0.2, 0.0)  # barrel only (negative), see LensDistortion
    vignetting: Range = (0.0, 0.6)
    channel_gain: Range = (0.93, 1.07)
    saturation: Range = (0.75, 1.25)
    auto_gain_probability: float = 0.5
    auto_gain_target: Range = (0.25, 0.5)  # mean brightness the auto-gain aims at
    gain: Range = (0.7, 1.4)
    gamma: Range = (0.8, 1.25)
    blur_probability: float = 0.5
    blur_sigma_px: Range = (0.3, 1.3)
    motion_blur_probability: float = 0.15
    motion_blur_px: tuple[int, int] = (3, 9)
    noise_sigma: Range = (0.0, 0.03)
    shot_noise: Range = (0.0, 0.03)
    jpeg_probability: float = 0.3
    jpeg_quality: tuple[int, int] = (55, 95)

    def __post_init__(self) -> None:
        if not 0 < self.texture_wavelength_mm[0] <= self.texture_wavelength_mm[1]:
            raise ValueError("texture_wavelength_mm must be an increasing range of positive "
                             f"lengths, got {self.texture_wavelength_mm}")


def _u(rng: np.random.Generator, r: Range) -> float:
    return float(rng.uniform(r[0], r[1]))


def draw_shading(rng: np.random.Generator, cfg: AppearanceConfig, base: Shading) -> Shading:
    """The renderer shading of one frame (colour, lighting, exposure)."""
    r = _u(rng, cfg.colour_r)
    g = r * _u(rng, cfg.green_over_red)
    return replace(base, colour=(r, g, g * _u(rng, cfg.blue_over_green)),
                   ambient=_u(rng, cfg.ambient), diffuse=_u(rng, cfg.diffuse),
                   specular=_u(rng, cfg.specular),
                   shininess=float(2 ** int(rng.integers(cfg.shininess_log2[0],
                                                         cfg.shininess_log2[1] + 1))),
                   light_mm=_u(rng, cfg.light_mm), exposure=_u(rng, cfg.exposure))


class LensDistortion:
    """One-parameter radial (barrel) distortion that keeps the image corners in place.

    In normalised coordinates (``x = (u - cx) / fx``) an output pixel at radius ``r_d`` shows
    the pinhole (undistorted) point at radius ``r_u = c r_d / (1 + k1 r_d^2)``, with
    ``c = 1 + k1 r_max^2`` so that the corners (``r_max``) map to themselves. For ``k1 < 0``
    (barrel) the centre is magnified by ``1 / c`` and every output pixel samples inside the
    rendered pinhole image, so no border is invented. ``k1 = 0`` is the identity.

    Parameters
    ----------
    camera : CameraModel
    k1 : float
        In ``(-1 / r_max^2, 0]``.
    """

    def __init__(self, camera: CameraModel, k1: float) -> None:
        k = camera.K
        self.camera = camera
        self._f = np.array([k[0, 0], k[1, 1]])
        self._c0 = np.array([k[0, 2], k[1, 2]])
        r_max2 = float((((camera.width - 1) / 2) / k[0, 0]) ** 2
                       + (((camera.height - 1) / 2) / k[1, 1]) ** 2)
        if not (k1 <= 0 and 1 + k1 * r_max2 > 0):
            raise ValueError(f"k1 must be in ({-1 / r_max2:.3f}, 0], got {k1}")
        self.k1 = float(k1)
        self._c = 1.0 + self.k1 * r_max2

    @property
    def is_identity(self) -> bool:
        return self.k1 == 0.0

    def source_maps(self) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
        """(H, W) float32 maps: for each output pixel, the pinhole-image column and row it shows."""
        cam = self.camera
        u, v = np.meshgrid(np.arange(cam.width, dtype=np.float64),
                           np.arange(cam.height, dtype=np.float64))
        xn = (u - self._c0[0]) / self._f[0]
        yn = (v - self._c0[1]) / self._f[1]
        s = self._c / (1.0 + self.k1 * (xn * xn + yn * yn))
        return ((xn * s * self._f[0] + self._c0[0]).astype(np.float32),
                (yn * s * self._f[1] + self._c0[1]).astype(np.float32))

    def distort_px(self, px: NDArray) -> NDArray[np.float64]:
        """(N, 2) pinhole pixels (column, row) -> where they appear in the distorted image.

        Inverts ``r_u = c r_d / (1 + k1 r_d^2)``: ``r_d = 2 r_u / (c + sqrt(c^2 - 4 k1 r_u^2))``.
        """
        p = np.asarray(px, dtype=np.float64).reshape(-1, 2)
        xn = (p - self._c0) / self._f
        ru2 = (xn * xn).sum(axis=1)
        ratio = 2.0 / (self._c + np.sqrt(self._c ** 2 - 4.0 * self.k1 * ru2))  # r_d / r_u
        return xn * ratio[:, None] * self._f + self._c0


def _texture(rng: np.random.Generator, cfg: AppearanceConfig, depth_mm: NDArray,
             rays_z1: NDArray, ct_T_cam: NDArray) -> tuple[NDArray, NDArray | None]:
    """Mottling in about [-1, 1] and a vessel mask (or None), both (H, W), at the hit points."""
    n_waves = 4
    dirs = rng.normal(size=(n_waves, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    lo, hi = np.log(cfg.texture_wavelength_mm[0]), np.log(cfg.texture_wavelength_mm[1])
    lam = np.exp(rng.uniform(lo, hi, size=(n_waves, 1)))
    waves_ct = dirs * (2 * np.pi / lam)
    phases = rng.uniform(0, 2 * np.pi, n_waves)
    vessel = rng.random() < cfg.vessel_probability
    vdir = rng.normal(size=(2, 3))
    vdir /= np.linalg.norm(vdir, axis=1, keepdims=True)
    vwaves_ct = vdir * (2 * np.pi / rng.uniform(5.0, 12.0, size=(2, 1)))
    width = _u(rng, cfg.vessel_width)
    r, t = ct_T_cam[:3, :3], ct_T_cam[:3, 3]
    # k . p_ct = (R^T k) . p_cam + k . t, with p_cam = depth * (x_n, y_n, 1)
    depth = np.where(np.isfinite(depth_mm), depth_mm, 0.0).astype(np.float32)
    p_cam = rays_z1 * depth[..., None]
    all_waves = np.concatenate([waves_ct, vwaves_ct])
    arg = p_cam @ (all_waves @ r).T.astype(np.float32) + (all_waves @ t + np.r_[phases, 0, 0]
                                                          ).astype(np.float32)
    tex = np.sin(arg[..., :n_waves]).mean(axis=-1) * np.float32(1.7)
    vmask = (np.abs(np.sin(arg[..., n_waves:]).sum(axis=-1)) < width) if vessel else None
    return tex, vmask


def randomise_image(rgb: NDArray[np.uint8], depth_mm: NDArray, ct_T_cam: NDArray,
                    rng: np.random.Generator, cfg: AppearanceConfig, *,
                    rays_z1: NDArray[np.float32], lens: LensDistortion) -> NDArray[np.uint8]:
    """Steps 2-5 of the module docstring on one rendered frame; returns (H, W, 3) uint8.

    ``rays_z1`` is the (H, W, 3) ray through each pixel scaled to z = 1 (``x_n, y_n, 1``);
    ``lens`` is the frame's distortion (drawn by the caller, who distorts the labels too).
    """
    img = rgb.astype(np.float32) * np.float32(1 / 255)
    tex, vmask = _texture(rng, cfg, depth_mm, rays_z1, ct_T_cam)
    img *= (1.0 + np.float32(_u(rng, cfg.texture_contrast)) * tex)[..., None]
    darkness = _u(rng, cfg.vessel_darkness)
    if vmask is not None:
        img[vmask] *= (1.0 - darkness * np.array([0.3, 1.0, 0.9])).astype(np.float32)
    if not lens.is_identity:
        mx, my = lens.source_maps()
        img = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    h, w = img.shape[:2]
    yy, xx = np.ogrid[:h, :w]
    r2 = ((xx - (w - 1) / 2) ** 2 + (yy - (h - 1) / 2) ** 2) / (((w - 1) / 2) ** 2
                                                                 + ((h - 1) / 2) ** 2)
    power = _u(rng, (1.0, 2.0))
    img *= (1.0 - _u(rng, cfg.vignetting) * r2 ** power).astype(np.float32)[..., None]
    img *= np.array([_u(rng, cfg.channel_gain) for _ in range(3)], dtype=np.float32)
    grey = img.mean(axis=-1, keepdims=True)
    img = grey + np.float32(_u(rng, cfg.saturation)) * (img - grey)
    if rng.random() < cfg.auto_gain_probability:
        mean = float(img.mean())
        gain = min(max(_u(rng, cfg.auto_gain_target) / max(mean, 1e-3), 0.5), 4.0)
    else:
        gain = _u(rng, cfg.gain)
    img = np.clip(img * np.float32(gain), 0.0, 1.0) ** np.float32(_u(rng, cfg.gamma))
    if rng.random() < cfg.blur_probability:
        img = cv2.GaussianBlur(img, (0, 0), _u(rng, cfg.blur_sigma_px))
    if rng.random() < cfg.motion_blur_probability:
        n = int(rng.integers(cfg.motion_blur_px[0], cfg.motion_blur_px[1] + 1))
        kernel = np.zeros((n, n), dtype=np.float32)
        kernel[n // 2, :] = 1.0 / n
        rot = cv2.getRotationMatrix2D(((n - 1) / 2, (n - 1) / 2), _u(rng, (0.0, 180.0)), 1.0)
        kernel = cv2.warpAffine(kernel, rot, (n, n))
        img = cv2.filter2D(img, -1, kernel / max(float(kernel.sum()), 1e-6))
    sigma = np.sqrt(np.float32(_u(rng, cfg.noise_sigma)) ** 2
                    + np.float32(_u(rng, cfg.shot_noise)) ** 2 * np.maximum(img, 0.0))
    img = img + sigma * rng.standard_normal(img.shape, dtype=np.float32)
    out = (np.clip(img, 0.0, 1.0) * 255 + 0.5).astype(np.uint8)
    if rng.random() < cfg.jpeg_probability:
        q = int(rng.integers(cfg.jpeg_quality[0], cfg.jpeg_quality[1] + 1))
        ok, buf = cv2.imencode(".jpg", out, [cv2.IMWRITE_JPEG_QUALITY, q])
        if ok:
            out = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    return np.ascontiguousarray(out)

