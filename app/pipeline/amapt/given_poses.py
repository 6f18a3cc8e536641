"""Camera poses given from outside for training frames: the views a drive really takes.

A network trained only on poses drawn around the centerline meets other views when it drives:
the controller's own mistakes put the tip against a carina, bent half-way into a lobe, or
retracting with the bend held. Training on the states the learned driver visits, labelled by
the truth, is the remedy of imitation learning (DAgger, Ross et al. 2011). In simulation those
poses are known: ``bench/drive_perception.py --poses-out`` writes the true camera pose of every
frame of an AMAPT-driven survey, and ``spreg dataset --poses FILE... --poses-fraction F`` draws
that share of its frames from them (each one jittered, see :class:`GivenPoses`), rendered and
labelled from the plan like every other frame.

File format (``.npz``): ``ct_T_cam`` float64 (N, 4, 4), OpenCV cameras in the plan's CT frame
(LPS mm), and ``source`` (a string: where they came from).
"""

from __future__ import annotations

import hashlib
import io
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from app.pipeline.amapt._dataset_geometry import DatasetError
from app.pipeline.atomic import write_bytes_atomic
from app.pipeline.transforms import TransformError, check_transform, rotation_about_axis

__all__ = ["GivenPoses", "PoseFileError", "jitter_pose", "load_poses", "save_poses"]


class PoseFileError(DatasetError):
    """A pose file that cannot be read or holds no valid camera pose; the message names it."""


def _check(ct_T_cam: NDArray, where: str) -> NDArray[np.float64]:
    a = np.asarray(ct_T_cam, dtype=np.float64)
    if a.ndim != 3 or a.shape[1:] != (4, 4) or len(a) == 0:
        raise PoseFileError(f"{where}: ct_T_cam must be (N, 4, 4) with N >= 1, got {a.shape}")
    for k, m in enumerate(a):
        try:
            check_transform(m, f"ct_T_cam[{k}]")
        except TransformError as e:
            raise PoseFileError(f"{where}: {e}") from e
    return a


def save_poses(path: str | os.PathLike, ct_T_cam: NDArray, *, source: str = "") -> Path:
    """Write camera poses (atomically) in the format of the module docstring."""
    a = _check(ct_T_cam, str(path))
    buf = io.BytesIO()
    np.savez_compressed(buf, ct_T_cam=a, source=np.array(source))
    return write_bytes_atomic(path, buf.getvalue())


def load_poses(*paths: str | os.PathLike) -> tuple[NDArray[np.float64], str]:
    """The poses of one or more files, concatenated, and their sources joined by '; '."""
    if not paths:
        raise PoseFileError("no pose file given")
    parts, sources = [], []
    for p in paths:
        try:
            with np.load(p, allow_pickle=False) as z:
                ct_T_cam = z["ct_T_cam"]
                sources.append(str(z["source"]) if "source" in z else Path(p).name)
        except (OSError, ValueError, KeyError) as e:
            raise PoseFileError(f"{p}: not a pose file ({e})") from e
        parts.append(_check(ct_T_cam, str(p)))
    return np.concatenate(parts), "; ".join(sources)


@dataclass(frozen=True, eq=False)
class GivenPoses:
    """Poses to draw a share of a dataset's frames from, and how each draw is jittered.

    Attributes
    ----------
    ct_T_cam : (N, 4, 4) float64
        The cameras (OpenCV, LPS mm). Those outside the plan's lumen are dropped by the frame
        generator (a drive on another surface of the same airways can leave it).
    fraction : float
        Chance that a frame comes from these poses instead of the sampler.
    position_sigma_mm : float
        Isotropic Gaussian jitter of the camera centre (kept only inside the lumen).
    tilt_sigma_rad : float
        The view axis tilts by a half-normal angle of this sigma toward a uniform azimuth.
    random_roll : bool
        Roll the camera about its axis uniformly (a drive's roll is one of many a scope has).
    source : str
        Where the poses came from (written to the manifest).
    """

    ct_T_cam: NDArray[np.float64]
    fraction: float
    position_sigma_mm: float = 0.5
    tilt_sigma_rad: float = math.radians(3.0)
    random_roll: bool = True
    source: str = ""

    def __post_init__(self) -> None:
        object.__setattr__(self, "ct_T_cam", _check(self.ct_T_cam, "given poses"))
        if not 0.0 < self.fraction <= 1.0:
            raise ValueError(f"the given-pose fraction must be in (0, 1], got {self.fraction}")
        if self.position_sigma_mm < 0 or self.tilt_sigma_rad < 0:
            raise ValueError("the given-pose jitter must be >= 0")

    def sha256(self) -> str:
        return hashlib.sha256(np.ascontiguousarray(self.ct_T_cam).tobytes()).hexdigest()

    def params(self) -> dict:
        """The manifest's record (the poses by count and hash, not by value)."""
        return {"n": len(self.ct_T_cam), "sha256": self.sha256(), "fraction": self.fraction,
                "position_sigma_mm": self.position_sigma_mm,
                "tilt_sigma_rad": self.tilt_sigma_rad, "random_roll": self.random_roll,
                "source": self.source}


def jitter_pose(ct_T_cam: NDArray, rng: np.random.Generator, given: GivenPoses,
                inside: Callable[[NDArray], bool]) -> NDArray[np.float64]:
    """One jittered copy of a camera: roll, tilt, then a shift that ``inside`` (a function of
    an (3,) point -> bool) accepts; the original centre when five shifts fail."""
    out = np.array(ct_T_cam, dtype=np.float64)
    rot = out[:3, :3]
    if given.random_roll:
        rot = rot @ rotation_about_axis([0.0, 0.0, 1.0], float(rng.uniform(-math.pi, math.pi)))
    tilt = abs(float(rng.normal(0.0, given.tilt_sigma_rad)))
    if tilt > 0:
        az = float(rng.uniform(-math.pi, math.pi))
        rot = rot @ rotation_about_axis([math.cos(az), math.sin(az), 0.0], tilt)
    out[:3, :3] = rot
    if given.position_sigma_mm > 0:
        for _ in range(5):
            cand = out[:3, 3] + rng.normal(0.0, given.position_sigma_mm, 3)
            if inside(cand):
                out[:3, 3] = cand
                break
    return out
