"""Initial guesses of ``ct_T_em`` for the global DA-ICP search (no assumption on how the patient
lies in the tracker's frame)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from app.pipeline.transforms import rotation_about_axis

__all__ = ["MIN_AXIS_MM", "axis_starts", "trachea_starts"]

MIN_AXIS_MM = 5.0  # trachea starts need the head and the trachea to span at least this
SMOOTH_POINTS = 3.0  # Gaussian sigma, in thinned points (about 1 mm apart), for arc lengths


def axis_starts(b: NDArray, c: NDArray, roll_steps: int) -> list[NDArray]:
    """Initial ``ct_T_em`` guesses: principal axes matched four ways, rolled about the first."""
    def axes(p: NDArray) -> NDArray:
        _, _, vt = np.linalg.svd(p - p.mean(axis=0), full_matrices=False)
        a = vt.T
        if np.linalg.det(a) < 0:
            a[:, 2] *= -1
        return a

    ab, ac = axes(b), axes(c)
    out = []
    for s1, s2 in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        flip = np.diag([s1, s2, s1 * s2])
        base = ac @ flip @ ab.T
        for k in range(roll_steps):
            r = rotation_about_axis(ac[:, 0], 2 * np.pi * k / roll_steps) @ base
            t = np.eye(4)
            t[:3, :3] = r
            t[:3, 3] = c.mean(axis=0) - r @ b.mean(axis=0)
            out.append(t)
    return out


def trachea_starts(b: NDArray, trachea_ct: NDArray, roll_steps: int,
                   first_mm: float = 30.0, skips_mm: tuple[float, ...] = (0.0, 20.0, 40.0)
                   ) -> list[NDArray]:
    """Starts that put ``first_mm`` of the trajectory (the scope enters through the trachea)
    along the upper trachea, pointing distally, turned about it in ``roll_steps`` steps: its
    first ``first_mm``, and the ``first_mm`` after ``skips_mm`` each (a recording begun in the
    mouth or the tube, before the trachea).

    Distances along the trajectory are measured on it smoothed over a few millimetres: the
    tracker's noise zigzags the raw samples (0.5 mm of noise on 1 mm steps adds half to the
    length), which would put every stretch short of where it belongs."""
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(
        ndimage.gaussian_filter1d(b, sigma=SMOOTH_POINTS, axis=0, mode="nearest"), axis=0),
        axis=1))])
    out: list[NDArray] = []
    for skip in skips_mm:
        if skip == 0.0 or arc[-1] > skip + first_mm:
            out += _trachea_starts(b[(arc >= skip) & (arc <= skip + first_mm)], trachea_ct,
                                   roll_steps, first_mm)
    return out


def _trachea_starts(head: NDArray, trachea_ct: NDArray, roll_steps: int,
                    first_mm: float) -> list[NDArray]:
    """:func:`trachea_starts` for one stretch ``head`` of the trajectory."""
    if len(head) < 5:
        return []
    axis_b = head[-1] - head[0]
    axis_c = trachea_ct[-1] - trachea_ct[0]
    if min(np.linalg.norm(axis_b), np.linalg.norm(axis_c)) < MIN_AXIS_MM:
        return []  # a head that comes back where it began, or a point-like trachea: no axis
    axis_b /= np.linalg.norm(axis_b)
    axis_c /= np.linalg.norm(axis_c)
    v = np.cross(axis_b, axis_c)
    cos = float(np.clip(axis_b @ axis_c, -1.0, 1.0))
    if np.linalg.norm(v) < 1e-9:
        other = [1.0, 0, 0] if abs(axis_b[0]) < 0.9 else [0, 1.0, 0]
        align = np.eye(3) if cos > 0 else rotation_about_axis(np.cross(axis_b, other), np.pi)
    else:
        align = rotation_about_axis(v, float(np.arccos(cos)))
    # the scope enters from above: put the head's centre just below the trachea's top
    arc_c = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(trachea_ct, axis=0), axis=1))])
    i = int(np.searchsorted(arc_c, min(first_mm / 2 + 10.0, arc_c[-1])))
    centre_c = trachea_ct[min(i, len(trachea_ct) - 1)]
    out = []
    for k in range(roll_steps):
        r = rotation_about_axis(axis_c, 2 * np.pi * k / roll_steps) @ align
        t = np.eye(4)
        t[:3, :3] = r
        t[:3, 3] = centre_c - r @ head.mean(axis=0)
        out.append(t)
    return out
