"""AMAPT training losses: eqs. 4 and 6-10 of the paper, with its weights c1..c7.

``L_total = L_vis + L_reg + w_KL * L_KL``                                    (eqs. 6, 10)

Per image, summed over the airway ids that exist (``branch_exists``), then averaged over the
batch:

- eq. 9, the adaptive weight ``f_i = max(c5, c6 - c7 * ||y_p^(i)||)``, with ``||y_p||`` in
  **centimetres**. Reasoning: the paper's weights are c5 = 0, c6 = 6, c7 = 0.2 and an airway is
  visible out to 4 cm. In cm, f falls from 6 at the lens to 5.2 at 4 cm: every visible airway
  keeps most of its weight, the nearer ones a little more, and ``c5 = 0`` only guards against a
  negative weight. In mm, f would reach 0 at 30 mm, so airways seen 30-40 mm away (a quarter of
  the visible range, and the ones the traversal must see next) would not be trained at all. The
  regression weights agree: in cm a 1 cm position error costs ``c3 * 1 = 1`` beside an
  orientation error of ``c4 * ||dy_o||^2 = 10 * 0.1`` and a visibility cross-entropy of about
  ``c1 * ln 2 = 1.4``; in mm the position term would outweigh the others a hundredfold. The same
  unit (``length_unit_mm = 10``) is used in eq. 8. For an airway that is not visible there is no
  reference point; its f is taken at ``||y_p|| = 0``, i.e. ``max(c5, c6)``, the full weight on
  "not visible".
- eq. 7, visibility. The printed equation keeps only the positive terms ``-y log y_hat``, which
  would be minimised by predicting "visible" everywhere; this is the full binary cross-entropy
  ``-[y log y_hat + (1 - y) log(1 - y_hat)]`` with the printed weights, c1 for isVis and c2 for
  subVis, computed from logits for stability.
- eq. 8, regression, only where isVis: ``c3 ||y_hat_p - y_p||^2`` (cm^2) +
  ``c4 ||y_hat_o - y_o||^2`` (unit vectors).
- eq. 4, ``L_KL = sum_i sum_j D_ij log(D_ij / (M_ij + eps))`` over the ``n`` rows of the
  attention maps. ``w_KL`` switches it off (0) for the ablation without gaze; frames without gaze
  are left out through ``gaze_mask``. If ``D`` is on a different token grid from ``M``, ``M`` is
  resized to it by bilinear interpolation (the paper's "linear interpolation") and its rows
  renormalised.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import torch
from torch.nn import functional as F  # noqa: N812 - the usual alias

from app.pipeline.amapt.model import AmaptOutput

__all__ = [
    "AmaptLoss",
    "AmaptTargets",
    "LossWeights",
    "adaptive_weight",
    "amapt_loss",
    "kl_attention",
    "resize_attention",
    "targets_from_batch",
]


@dataclass(frozen=True)
class LossWeights:
    """Hyper-parameters of eqs. 4 and 7-10; defaults are the paper's.

    ``kl_weight`` multiplies L_KL (1 in eq. 10; 0 for the ablation). ``length_unit_mm`` is the
    length unit of eqs. 8-9 in mm (10: centimetres, see the module notes). ``eps`` is eq. 4's.
    """

    c1: float = 2.0
    c2: float = 2.0
    c3: float = 1.0
    c4: float = 10.0
    c5: float = 0.0
    c6: float = 6.0
    c7: float = 0.2
    kl_weight: float = 1.0
    length_unit_mm: float = 10.0
    eps: float = 1e-8

    def __post_init__(self) -> None:
        if not self.length_unit_mm > 0:
            raise ValueError(f"length_unit_mm must be positive, got {self.length_unit_mm}")
        if self.kl_weight < 0:
            raise ValueError(f"kl_weight must be non-negative, got {self.kl_weight}")


class AmaptTargets(NamedTuple):
    """Ground truth for a batch (the data set's keys).

    is_vis, sub_vis : (B, A) 0/1.
    position_mm : (B, A, 3) reference point in ``cam``, mm (anything, e.g. NaN, where not visible).
    direction : (B, A, 3) unit tangent in ``cam`` (anything where not visible).
    branch_exists : (A,) or (B, A) bool, the airway ids of the patient's tree.
    attention : (B, n, n) physician attention map D, rows summing to 1; None: no KL term.
    gaze_mask : (B,) bool, frames that have gaze (default all, when ``attention`` is given).
    """

    is_vis: torch.Tensor
    sub_vis: torch.Tensor
    position_mm: torch.Tensor
    direction: torch.Tensor
    branch_exists: torch.Tensor
    attention: torch.Tensor | None = None
    gaze_mask: torch.Tensor | None = None


class AmaptLoss(NamedTuple):
    """Scalar tensors, batch means: ``total = location + kl_weight * kl``, ``location = vis + reg``
    (eq. 6), ``vis = vis_is + vis_sub`` (eq. 7), ``reg = reg_pos + reg_dir`` (eq. 8); ``kl`` is
    eq. 4 unweighted."""

    total: torch.Tensor
    location: torch.Tensor
    vis: torch.Tensor
    reg: torch.Tensor
    kl: torch.Tensor
    vis_is: torch.Tensor
    vis_sub: torch.Tensor
    reg_pos: torch.Tensor
    reg_dir: torch.Tensor

    def as_floats(self) -> dict[str, float]:
        """Every term as a Python float, for logging."""
        return {k: float(v.detach()) for k, v in self._asdict().items()}


_KEYS = ("is_vis", "sub_vis", "position_mm", "direction", "branch_exists")


def targets_from_batch(batch: Mapping[str, Any], *, device: torch.device | str | None = None,
                       attention: Any = None, gaze_mask: Any = None) -> AmaptTargets:
    """Build :class:`AmaptTargets` from a batch of the data set's arrays or tensors.

    Uses ``is_vis``, ``sub_vis`` (B, A), ``position_mm``, ``direction`` (B, A, 3) and
    ``branch_exists`` ((A,) or (B, A)); ``attention`` and ``gaze_mask`` come from the arguments or,
    if absent, from the batch keys of the same names.
    """
    missing = [k for k in _KEYS if k not in batch]
    if missing:
        raise KeyError(f"batch lacks the key(s) {missing}; it has {sorted(batch)}")

    def tensor(value: Any, dtype: torch.dtype) -> torch.Tensor:
        if isinstance(value, torch.Tensor):
            return value.to(device=device, dtype=dtype)
        return torch.as_tensor(np.asarray(value), dtype=dtype, device=device)

    if attention is None:
        attention = batch.get("attention")
    if gaze_mask is None:
        gaze_mask = batch.get("gaze_mask")
    return AmaptTargets(
        is_vis=tensor(batch["is_vis"], torch.float32),
        sub_vis=tensor(batch["sub_vis"], torch.float32),
        position_mm=tensor(batch["position_mm"], torch.float32),
        direction=tensor(batch["direction"], torch.float32),
        branch_exists=tensor(batch["branch_exists"], torch.bool),
        attention=None if attention is None else tensor(attention, torch.float32),
        gaze_mask=None if gaze_mask is None else tensor(gaze_mask, torch.bool),
    )


def adaptive_weight(position_mm: torch.Tensor, is_vis: torch.Tensor,
                    weights: LossWeights = LossWeights()) -> torch.Tensor:
    """Eq. 9: ``f = max(c5, c6 - c7 * ||y_p||)``, ``||y_p||`` in ``weights.length_unit_mm``
    (cm by default), the distance taken as 0 for airways that are not visible (so f = c6;
    eq. 8 masks their terms anyway). (B, A, 3), (B, A) -> (B, A)."""
    vis = is_vis > 0.5
    dist = torch.linalg.vector_norm(torch.nan_to_num(position_mm), dim=-1)
    dist = torch.where(vis, dist, torch.zeros_like(dist)) / weights.length_unit_mm
    return torch.clamp(weights.c6 - weights.c7 * dist, min=weights.c5)


def resize_attention(attention: torch.Tensor, src_hw: tuple[int, int],
                     dst_hw: tuple[int, int]) -> torch.Tensor:
    """Resize an attention map (B, n, n) over an ``src_hw`` token grid to ``dst_hw`` (bilinear
    along both the query and the key grid), rows renormalised to sum to 1."""
    b, n, n2 = attention.shape
    (sh, sw), (dh, dw) = src_hw, dst_hw
    if n != n2 or n != sh * sw:
        raise ValueError(f"attention {tuple(attention.shape)} does not fit the grid {src_hw}")
    if (sh, sw) == (dh, dw):
        return attention
    # Keys: each (query) row is an image over the grid.
    x = attention.reshape(b * n, 1, sh, sw)
    x = F.interpolate(x, size=(dh, dw), mode="bilinear", align_corners=False)
    x = x.reshape(b, sh, sw, dh * dw).permute(0, 3, 1, 2).reshape(b * dh * dw, 1, sh, sw)
    # Queries: each key column is an image over the grid.
    x = F.interpolate(x, size=(dh, dw), mode="bilinear", align_corners=False)
    x = x.reshape(b, dh * dw, dh * dw).transpose(1, 2).clamp_min(0.0)
    return x / x.sum(dim=-1, keepdim=True).clamp_min(torch.finfo(x.dtype).tiny)


def kl_attention(attention: torch.Tensor, target: torch.Tensor, *, eps: float = 1e-8,
                 attention_grid: tuple[int, int] | None = None,
                 target_grid: tuple[int, int] | None = None) -> torch.Tensor:
    """Eq. 4 per image: ``sum_i sum_j D_ij log(D_ij / (M_ij + eps))``, (B,).

    ``attention`` is M (B, n, n), ``target`` is D (B, m, m). When ``m != n`` both grids must be
    given and M is resized to D's grid (:func:`resize_attention`).
    """
    if attention.ndim != 3 or target.ndim != 3 or attention.shape[0] != target.shape[0]:
        raise ValueError(f"attention {tuple(attention.shape)} and target {tuple(target.shape)} "
                         "must both be (B, n, n) with the same B")
    if attention.shape[1:] != target.shape[1:]:
        if attention_grid is None or target_grid is None:
            raise ValueError(f"attention {tuple(attention.shape)} and target "
                             f"{tuple(target.shape)} differ: give attention_grid and target_grid")
        attention = resize_attention(attention, attention_grid, target_grid)
    d = target.to(attention.dtype)
    kl = torch.xlogy(d, d) - d * torch.log(attention + eps)
    return kl.sum(dim=(1, 2))


def amapt_loss(output: AmaptOutput, targets: AmaptTargets,
               weights: LossWeights = LossWeights(), *,
               attention_grid: tuple[int, int] | None = None,
               target_grid: tuple[int, int] | None = None) -> AmaptLoss:
    """The total loss of eq. 10 and its terms (see the module notes for the conventions).

    ``attention_grid`` / ``target_grid``: token grids of M and D, needed only when they differ.
    """
    logits = output.vis_logits
    b, a, _ = logits.shape
    if targets.is_vis.shape != (b, a) or targets.sub_vis.shape != (b, a):
        raise ValueError(f"is_vis / sub_vis must be ({b}, {a}), got {tuple(targets.is_vis.shape)}"
                         f" / {tuple(targets.sub_vis.shape)}")
    for name in ("position_mm", "direction"):
        if getattr(targets, name).shape != (b, a, 3):
            raise ValueError(f"{name} must be ({b}, {a}, 3), got "
                             f"{tuple(getattr(targets, name).shape)}")
    exists = targets.branch_exists.to(torch.bool)
    if exists.shape == (a,):
        exists = exists.expand(b, a)
    if exists.shape != (b, a):
        raise ValueError(f"branch_exists must be ({a},) or ({b}, {a}), got {tuple(exists.shape)}")
    exists_f = exists.to(logits.dtype)
    y_vis = targets.is_vis.to(logits.dtype)
    y_sub = targets.sub_vis.to(logits.dtype)
    seen = (y_vis > 0.5) & exists
    if not (torch.isfinite(targets.position_mm[seen]).all()
            and torch.isfinite(targets.direction[seen]).all()):
        raise ValueError("position_mm / direction must be finite for every visible airway")

    f = adaptive_weight(targets.position_mm, y_vis, weights) * exists_f  # eq. 9
    bce_is = F.binary_cross_entropy_with_logits(logits[..., 0], y_vis, reduction="none")
    bce_sub = F.binary_cross_entropy_with_logits(logits[..., 1], y_sub, reduction="none")
    vis_is = (f * weights.c1 * bce_is).sum(dim=1).mean()  # eq. 7
    vis_sub = (f * weights.c2 * bce_sub).sum(dim=1).mean()

    gate = f * seen.to(logits.dtype)  # eq. 8: only where isVis
    unit = weights.length_unit_mm
    pos_target = torch.nan_to_num(targets.position_mm.to(logits.dtype))
    dir_target = torch.nan_to_num(targets.direction.to(logits.dtype))
    pos_err = ((output.position_mm - pos_target) / unit).square().sum(dim=-1)
    dir_err = (output.direction - dir_target).square().sum(dim=-1)
    reg_pos = (gate * weights.c3 * pos_err).sum(dim=1).mean()
    reg_dir = (gate * weights.c4 * dir_err).sum(dim=1).mean()

    kl = logits.new_zeros(())
    if targets.attention is not None:
        per_image = kl_attention(output.attention, targets.attention, eps=weights.eps,
                                 attention_grid=attention_grid, target_grid=target_grid)
        if targets.gaze_mask is not None:
            mask = targets.gaze_mask.to(device=per_image.device, dtype=torch.bool)
            per_image = torch.where(mask, per_image, torch.zeros_like(per_image))
        kl = per_image.sum() / b

    vis = vis_is + vis_sub
    reg = reg_pos + reg_dir
    location = vis + reg  # eq. 6
    total = location + weights.kl_weight * kl if weights.kl_weight else location  # eq. 10
    return AmaptLoss(total, location, vis, reg, kl, vis_is, vis_sub, reg_pos, reg_dir)
