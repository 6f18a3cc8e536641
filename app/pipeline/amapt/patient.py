"""Train AMAPT for one patient from that patient's plan: the workstation's "train" model choice.

:func:`train_for_patient` renders a data set of the plan's own lumen (:mod:`.dataset`), trains
the network on it under a wall-time budget (:mod:`.train`) and returns where the weights are.
It is the same as ``spreg dataset`` followed by ``spreg train``, with one progress report
over both (rendering takes the first ``render_share`` of the bar) so that a page can show it.
The rendered frames are deleted once the model is written unless ``keep_dataset`` is set (a
few hundred MB); the checkpoint and ``history.json`` stay beside the model.
"""

from __future__ import annotations

import math
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from app.pipeline.plan import Plan

__all__ = ["PatientModel", "PatientTrainingConfig", "train_for_patient"]

Progress = Callable[[float, str], None]


@dataclass(frozen=True)
class PatientTrainingConfig:
    """How much to render and how long to train.

    ``n_frames`` frames of ``image_px`` square (the network's input); ``time_budget_s`` of
    training (rendering comes on top: 40-80 frames/s on 2 cores with one worker, by processor);
    ``max_steps`` caps the optimizer steps (None: only the budget and the epochs); ``lr`` is
    Adam's rate (3e-4 learnt faster than the paper's 1e-4 in the short runs a CPU affords) and
    ``lr_schedule`` how it
    changes ("cosine": it falls as the budget runs out, so that the run ends settled);
    ``init_weights`` a model file of the same network to start from (the shipped default:
    lumen and bifurcation features carry over between patients) instead of random weights;
    ``batch_size``, ``d_model`` and ``head_hidden`` as in
    :class:`~app.pipeline.amapt.train.TrainConfig`; ``render_workers`` processes render the
    frames (:func:`~app.pipeline.amapt.dataset.generate_dataset`).
    """

    n_frames: int = 6000
    time_budget_s: float = 20 * 60.0
    image_px: int = 160
    lr: float = 3e-4
    lr_schedule: str = "cosine"
    init_weights: str | None = None
    batch_size: int = 32
    d_model: int = 256
    head_hidden: int = 256
    seed: int = 0
    max_steps: int | None = None
    render_share: float = 0.1
    keep_dataset: bool = False
    render_workers: int = 1

    def __post_init__(self) -> None:
        if self.n_frames < 2:
            raise ValueError(f"n_frames must be >= 2 (one to train, one to validate), got "
                             f"{self.n_frames}")
        if not (self.time_budget_s > 0 and math.isfinite(self.time_budget_s)):
            raise ValueError(f"time_budget_s must be positive, got {self.time_budget_s}")
        if self.image_px < 32:
            raise ValueError(f"image_px must be >= 32, got {self.image_px}")
        if not 0.0 <= self.render_share < 1.0:
            raise ValueError(f"render_share must be in [0, 1), got {self.render_share}")


@dataclass(frozen=True)
class PatientModel:
    """The outcome: the weights, and what the last validation said (generations 0-3)."""

    model_path: Path
    frames: int
    steps: int
    epochs_done: int
    wall_s: float
    validation: dict | None

    def summary(self) -> str:
        """One sentence for the page."""
        head = (f"trained on {self.frames} frames rendered from this plan: {self.steps} steps, "
                f"{self.epochs_done} epochs in {self.wall_s / 60:.1f} min")
        v = self.validation
        if not v:
            return head + " (no complete epoch yet, so no validation figures)."
        return (head + f"; validation isVis F1 {v['is_vis_f1']:.2f}, subVis F1 "
                f"{v['sub_vis_f1']:.2f}, position {v['position_error_median_mm']:.1f} mm, "
                f"orientation {v['orientation_error_median_deg']:.0f} deg.")


def train_for_patient(plan: Plan, out_dir: str | os.PathLike,
                      config: PatientTrainingConfig | None = None, *,
                      progress: Progress | None = None,
                      clock: Callable[[], float] = time.monotonic) -> PatientModel:
    """Render ``plan``'s lumen, train AMAPT on it and write ``out_dir/model/model.pt``.

    ``progress(fraction, message)`` covers both stages; raising from it stops the run (the
    exception propagates; the frames rendered so far stay in ``out_dir/dataset``).
    ``out_dir`` must not hold an earlier model (``FileExistsError``).
    """
    from app.pipeline.amapt.dataset import DatasetConfig, LumenScene, generate_dataset
    from app.pipeline.amapt.train import TrainConfig, train
    from app.pipeline.render import CameraModel

    cfg = config or PatientTrainingConfig()
    report = progress or (lambda f, m: None)
    out = Path(out_dir)
    if (out / "model").exists():
        raise FileExistsError(f"{out / 'model'} exists: choose a new folder")
    t0 = clock()
    mesh = plan.lumen_mesh
    scene = LumenScene(plan.tree, np.asarray(mesh.vertices), np.asarray(mesh.faces),
                       plan.ct_info.series_instance_uid or "")
    fov = DatasetConfig().camera.fov_rad
    data_cfg = DatasetConfig(camera=CameraModel(cfg.image_px, cfg.image_px, fov))
    share = cfg.render_share
    n = int(cfg.n_frames)

    def rendered(fraction: float, _message: str) -> None:
        report(share * fraction, f"rendering training frames {round(fraction * n)}/{n}")

    dataset = generate_dataset(scene, out / "dataset", n, seed=cfg.seed, config=data_cfg,
                               overwrite=True, progress=rendered, workers=cfg.render_workers)
    budget = cfg.time_budget_s

    def trained(fraction: float, message: str) -> None:
        left = max(budget - (clock() - t_train), 0.0)
        report(share + (1.0 - share) * fraction,
               f"training: {message}, at most {left / 60:.0f} min left")

    t_train = clock()
    result = train(TrainConfig(lr=cfg.lr, batch_size=cfg.batch_size,
                               image_size=(cfg.image_px, cfg.image_px), d_model=cfg.d_model,
                               head_hidden=cfg.head_hidden, seed=cfg.seed, time_budget_s=budget,
                               max_steps=cfg.max_steps, half=True,
                               lr_schedule=cfg.lr_schedule, init_weights=cfg.init_weights),
                   dataset, out / "model", tree=plan.tree, progress=trained, clock=clock)
    if not cfg.keep_dataset:
        shutil.rmtree(out / "dataset", ignore_errors=True)
    validation = next((h["val"] for h in reversed(result.history) if h.get("val")), None)
    return PatientModel(result.model_path, n, result.steps, result.epochs_done, clock() - t0,
                        validation)
