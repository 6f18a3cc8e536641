"""Training the AMAPT network on a generated data set (paper section II-A, "Implementation").

:func:`train` runs Adam (lr 1e-4, batch 32: the paper's) on the loss of eq. 10
(:func:`~app.pipeline.amapt.losses.amapt_loss` with the paper's weights c1..c7) over an
:class:`~app.pipeline.amapt.dataset.AmaptDataset`, and writes into ``out_dir``:

- ``checkpoint.pt``: model, optimizer, position in the run and the history, written atomically
  (temporary file + ``os.replace``) every ``checkpoint_every_steps`` steps, at the end of
  every epoch and when the run stops; ``resume=True`` continues from it, batch for batch as
  an uninterrupted run;
- ``model.pt``: the weights (:func:`~app.pipeline.amapt.model.save_model`) after the last
  epoch, or when the time budget runs out, with the signature of the data set's airway tree
  (:mod:`~app.pipeline.amapt.tree_match`) and, where torch has a quantised CPU engine, the
  int8 calibration of its backbone measured on up to 256 validation frames
  (:mod:`~app.pipeline.amapt.quantize`);
- ``history.json``: per epoch, the mean training loss terms and the validation metrics.

Data. Frames are split by frame into training and validation (``val_fraction``, a seeded
permutation); every epoch visits the training frames in the order
``numpy.random.default_rng([seed, epoch]).permutation``. Images are resized to the model's
``image_size`` once, when loaded (the camera's field of view is kept, so positions in ``cam``
are unchanged). All frames are held in memory (uint8: about 77 kB per 160 x 160 frame).

Gaze. The KL term of eq. 4 needs the physician attention map D of each frame. With
``gaze="synthetic"`` (the default) D comes from :func:`~app.pipeline.amapt.gaze.synthetic_gaze`
on the frame's own labels: the physician looks mostly at the farthest visible airway (the lumen
the scope is about to enter), then at the visible bifurcations; the samples become the eq. 3
heatmap and D (:func:`~app.pipeline.amapt.gaze.physician_attention_map`; every row the same).
Each frame's gaze is drawn from ``default_rng([seed, 7, frame_index])``, so it is the same in
every epoch and run. ``kl=False`` is the ablation without the gaze prior (``w_KL = 0``).

Schedule. The paper keeps Adam's rate constant; ``lr_schedule="cosine"`` lets it fall to a fiftieth
along half a cosine, which settles a short run (a CPU's hours) better. ``init_weights`` starts
from a saved model instead of random weights: going on with a fresh data set when a run begins
to fit its frames rather than the airways, or fine-tuning.

Validation metrics (:func:`perception_metrics`), for the airway ids of generations 0-3 when the
tree is known (all ids of the data set otherwise): isVis and subVis F1 (thresholded at 0.5,
micro-averaged over frames and ids), and, over the airways that are truly visible, the median
reference-point position error (mm) and the median angle between predicted and true direction
(radians; reports give degrees).

Devices. A CUDA GPU is used when present (``device=None``). Launched by ``torchrun`` (which sets
``WORLD_SIZE``, ``RANK`` and ``LOCAL_RANK``), the same call trains with
``DistributedDataParallel``: one process per GPU (NCCL; gloo on CPU), each taking every
``WORLD_SIZE``-th frame of the epoch's order, so the global batch is ``WORLD_SIZE`` times
``batch_size``; rank 0 validates, writes the files and reports progress. For example
``torchrun --standalone --nproc_per_node=4 -m app.cli train DATASET --out MODEL_DIR``.
"""

from __future__ import annotations

import io
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import torch
from numpy.typing import NDArray
from torch import distributed as dist

from app.pipeline.airway_tree import AirwayTree
from app.pipeline.amapt.dataset import AmaptDataset, tree_sha256
from app.pipeline.amapt.gaze import NoGazeError, physician_attention_map, synthetic_gaze
from app.pipeline.amapt.losses import LossWeights, amapt_loss, targets_from_batch
from app.pipeline.amapt.model import (
    AmaptModel,
    AmaptOutput,
    load_model,
    preprocess,
    save_model,
    token_grid,
)
from app.pipeline.amapt.quantize import calibrate_model_file, int8_engine
from app.pipeline.amapt.tree_match import tree_signature
from app.pipeline.atomic import remove_stale_temporaries, write_bytes_atomic, write_json_atomic

__all__ = [
    "CheckpointError",
    "PerceptionMetrics",
    "TrainConfig",
    "TrainResult",
    "LR_SCHEDULES",
    "eval_airway_mask",
    "learning_rate",
    "load_frames",
    "perception_metrics",
    "predict_frames",
    "synthetic_attention",
    "train",
]

Progress = Callable[[float, str], None]
LR_SCHEDULES = ("constant", "cosine")
CHECKPOINT = "checkpoint.pt"
MODEL = "model.pt"
HISTORY = "history.json"
_CKPT_FORMAT = "spreg-amapt-checkpoint"
_CKPT_VERSION = 1
_LABEL_KEYS = ("is_vis", "sub_vis", "position_mm", "direction", "ref_px", "frame_index")
#: TrainConfig fields that may change when a run is resumed.
_RESUMABLE = {"epochs", "time_budget_s", "max_steps", "checkpoint_every_steps",
              "checkpoint_every_epochs", "half", "device"}


class CheckpointError(ValueError):
    """A checkpoint that cannot be resumed (another format, config or data set)."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training run (saved in the checkpoint).

    Attributes
    ----------
    epochs, batch_size, lr : the paper's 120, 32 and 1e-4 by default.
    backbone, image_size, d_model, head_hidden : the network (:class:`AmaptConfig`); resnet18 at
        160 x 160 px is the CPU default (about 50 frames/s of inference on 2 cores), with
        ``head_hidden`` 256 so that its float16 file stays under 25 MB (12.3 M parameters).
    kl : the KL term of eq. 4 on (the paper) or off (the ablation).
    gaze : "synthetic" (see the module notes) or "none" (no D: the KL term is off too).
    loss : weights of eqs. 7-10 (``kl_weight`` is set by ``kl``).
    val_fraction : share of the frames held out for validation.
    seed : seeds the weights, the split, the frame order and the synthetic gaze.
    checkpoint_every_steps, checkpoint_every_epochs : checkpoint every this many steps and
        at the end of every this many epochs (and always when the run ends).
    time_budget_s : stop (checkpoint, write the model) once this much wall time has run out.
    max_steps : stop after this many optimizer steps in all (None: no limit).
    half : write ``model.pt`` in float16.
    device : "cpu", "cuda", "cuda:1"...; None picks CUDA when present.
    lr_schedule : "constant" (the paper's) or "cosine": the rate falls from ``lr`` to
        ``lr / 50`` along half a cosine over the run (its share done: steps over all steps,
        or wall time over ``time_budget_s`` when that is larger).
    init_weights : a model file (:func:`~app.pipeline.amapt.model.save_model`) whose weights
        start the run instead of random ones (fine-tuning, or going on with new data); it must
        have this run's backbone, size and number of airway ids.
    """

    epochs: int = 120
    batch_size: int = 32
    lr: float = 1e-4
    backbone: str = "resnet18"
    image_size: tuple[int, int] = (160, 160)
    d_model: int = 256
    head_hidden: int = 256
    kl: bool = True
    gaze: str = "synthetic"
    loss: LossWeights = field(default_factory=LossWeights)
    val_fraction: float = 0.1
    seed: int = 0
    checkpoint_every_steps: int = 200
    checkpoint_every_epochs: int = 1
    time_budget_s: float | None = None
    max_steps: int | None = None
    half: bool = False
    device: str | None = None
    lr_schedule: str = "constant"
    init_weights: str | None = None

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1:
            raise ValueError(f"epochs and batch_size must be >= 1, got {self.epochs}, "
                             f"{self.batch_size}")
        if not (self.lr > 0 and math.isfinite(self.lr)):
            raise ValueError(f"lr must be positive, got {self.lr}")
        if self.gaze not in ("synthetic", "none"):
            raise ValueError(f"gaze must be 'synthetic' or 'none', got {self.gaze!r}")
        if self.lr_schedule not in LR_SCHEDULES:
            raise ValueError(f"lr_schedule must be one of {LR_SCHEDULES}, got "
                             f"{self.lr_schedule!r}")
        if not 0 <= self.val_fraction < 1:
            raise ValueError(f"val_fraction must be in [0, 1), got {self.val_fraction}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {self.max_steps}")
        if self.time_budget_s is not None and not self.time_budget_s > 0:
            raise ValueError(f"time_budget_s must be positive, got {self.time_budget_s}")
        if self.checkpoint_every_steps < 1 or self.checkpoint_every_epochs < 1:
            raise ValueError("checkpoint_every_steps and checkpoint_every_epochs must be >= 1")
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))

    @property
    def uses_gaze(self) -> bool:
        return self.kl and self.gaze != "none"

    @property
    def loss_weights(self) -> LossWeights:
        return replace(self.loss, kl_weight=self.loss.kl_weight if self.uses_gaze else 0.0)

    def to_dict(self) -> dict:
        return json.loads(json.dumps(asdict(self)))


@dataclass(frozen=True)
class PerceptionMetrics:
    """Validation or benchmark figures (see the module notes for what they cover)."""

    is_vis_f1: float
    sub_vis_f1: float
    position_error_median_mm: float
    orientation_error_median_rad: float
    n_frames: int
    n_visible: int  # truly visible (frame, airway) pairs behind the two medians

    def report(self) -> dict[str, float]:
        """The figures with the angle in degrees (for tables and JSON reports)."""
        return {"is_vis_f1": self.is_vis_f1, "sub_vis_f1": self.sub_vis_f1,
                "position_error_median_mm": self.position_error_median_mm,
                "orientation_error_median_deg": math.degrees(self.orientation_error_median_rad),
                "n_frames": self.n_frames, "n_visible": self.n_visible}


@dataclass(frozen=True)
class TrainResult:
    model_path: Path
    checkpoint_path: Path
    history: tuple[dict, ...]
    steps: int
    epochs_done: int
    stopped_early: bool  # the time budget or max_steps ended the run before ``epochs``
    wall_s: float


# --- data ------------------------------------------------------------------------------------
def load_frames(dataset: AmaptDataset, image_size: tuple[int, int]) -> dict[str, NDArray]:
    """Every frame's image (resized to ``image_size`` = (H, W)) and labels, in memory."""
    h, w = image_size
    out: dict[str, list[NDArray]] = {k: [] for k in ("images", *_LABEL_KEYS)}
    for shard in dataset.iter_shards():
        imgs = shard["images"]
        if imgs.shape[1:3] != (h, w):
            imgs = np.stack([cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) for im in imgs])
        out["images"].append(imgs)
        for k in _LABEL_KEYS:
            out[k].append(shard[k])
    if not out["images"]:
        raise ValueError(f"{dataset.path}: the data set has no frames")
    return {k: np.concatenate(v) for k, v in out.items()}


def synthetic_attention(frames: dict[str, NDArray], source_hw: tuple[int, int],
                        grid_hw: tuple[int, int], seed: int
                        ) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Per frame the token distribution ``g`` (N, n) of its synthetic gaze (D = 1 g^T), and
    whether it has any (N,) (False: the whole recording fell in a blink).

    ``ref_px`` is in pixels of the data set's images, ``source_hw``; the heatmap is made there
    and binned onto ``grid_hw``, which the resize to the model's input does not change.
    """
    n_frames = len(frames["is_vis"])
    g = np.zeros((n_frames, grid_hw[0] * grid_hw[1]), np.float32)
    ok = np.zeros(n_frames, bool)
    for k in range(n_frames):
        vis = frames["is_vis"][k].astype(bool)
        dist_mm = np.linalg.norm(frames["position_mm"][k], axis=1)
        farthest_first = [int(i) for i in np.argsort(-dist_mm) if vis[i]]
        focus = farthest_first[:1] + [int(i) for i in np.flatnonzero(frames["sub_vis"][k])]
        rng = np.random.default_rng([int(seed), 7, int(frames["frame_index"][k])])
        gaze = synthetic_gaze(frames["ref_px"][k], vis, focus, source_hw, rng)
        try:
            d = physician_attention_map(gaze.points_px, source_hw, grid_hw, valid=gaze.valid)
        except NoGazeError:
            continue
        g[k], ok[k] = d[0], True
    return g, ok


def eval_airway_mask(branch_exists: NDArray, tree: AirwayTree | None = None,
                     max_generation: int = 3) -> NDArray[np.bool_]:
    """(A,) ids the metrics cover: existing ones of generation <= ``max_generation`` (all
    existing ones without a tree)."""
    mask = np.asarray(branch_exists, dtype=bool).copy()
    if tree is not None:
        gen = np.full(mask.shape, max_generation + 1)
        for b in tree.branches[: len(mask)]:
            gen[b.id] = b.generation
        mask &= gen <= max_generation
    return mask


def _f1(pred: NDArray[np.bool_], true: NDArray[np.bool_]) -> float:
    tp = float(np.sum(pred & true))
    denom = float(np.sum(pred) + np.sum(true))
    return 1.0 if denom == 0 else 2.0 * tp / denom


def perception_metrics(p_vis: NDArray, p_sub: NDArray, position_mm: NDArray, direction: NDArray,
                       labels: dict[str, NDArray], airways: NDArray, *,
                       threshold: float = 0.5) -> PerceptionMetrics:
    """Metrics of predictions (N, A), (N, A), (N, A, 3), (N, A, 3) against ``labels`` (the data
    set's ``is_vis``, ``sub_vis``, ``position_mm``, ``direction``) over the ids in ``airways``
    (A,) bool."""
    cols = np.asarray(airways, dtype=bool)
    true_vis = labels["is_vis"][:, cols].astype(bool)
    true_sub = labels["sub_vis"][:, cols].astype(bool)
    is_f1 = _f1(np.asarray(p_vis)[:, cols] >= threshold, true_vis)
    sub_f1 = _f1(np.asarray(p_sub)[:, cols] >= threshold, true_sub)
    pos_err = np.linalg.norm(np.asarray(position_mm)[:, cols] - labels["position_mm"][:, cols],
                             axis=-1)[true_vis]
    d_pred = np.asarray(direction, dtype=np.float64)[:, cols][true_vis]
    d_true = labels["direction"][:, cols][true_vis].astype(np.float64)
    cos = np.sum(d_pred * d_true, axis=-1) / np.maximum(
        np.linalg.norm(d_pred, axis=-1) * np.linalg.norm(d_true, axis=-1), 1e-12)
    ang = np.arccos(np.clip(cos, -1.0, 1.0))
    nan = float("nan")
    return PerceptionMetrics(is_f1, sub_f1, float(np.median(pos_err)) if pos_err.size else nan,
                             float(np.median(ang)) if ang.size else nan, len(true_vis),
                             int(true_vis.sum()))


# --- distributed -----------------------------------------------------------------------------
@dataclass(frozen=True)
class _Dist:
    rank: int = 0
    world: int = 1

    @property
    def active(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def _setup_device(config: TrainConfig) -> tuple[torch.device, _Dist]:
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        name = config.device or ("cuda" if torch.cuda.is_available() else "cpu")
        return torch.device(name), _Dist()
    local = int(os.environ.get("LOCAL_RANK", "0"))
    cuda = torch.cuda.is_available() and config.device != "cpu"
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if cuda else "gloo")
    if cuda:
        torch.cuda.set_device(local)
    return torch.device(f"cuda:{local}" if cuda else "cpu"), _Dist(dist.get_rank(), world)


def _any(flag: bool, env: _Dist, device: torch.device) -> bool:
    """True on every rank when it is true on one (keeps the ranks stepping together)."""
    if not env.active:
        return flag
    t = torch.tensor([1.0 if flag else 0.0], device=device)
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item() > 0)


# --- checkpoints -----------------------------------------------------------------------------
def _dataset_id(dataset: AmaptDataset) -> dict:
    m = dataset.manifest
    return {"n_frames": len(dataset), "seed": m.get("seed"),
            "tree_sha256": dataset.tree_sha256,
            "shards": [s["sha256"] for s in m.get("shards", [])]}


def _trained_on(dataset: AmaptDataset, tree: AirwayTree | None) -> dict | None:
    """The signature of the data set's airway tree for the model file: the whole signature
    when ``tree`` is that tree, its SHA-256 alone otherwise, None for a manifest without it."""
    sha = dataset.tree_sha256
    if sha is None:
        return None
    if tree is not None:
        sig = tree_signature(tree)
        if sig["tree_sha256"] == sha:
            return sig
    return {"tree_sha256": sha}


def _save_checkpoint(path: Path, model: AmaptModel, opt: torch.optim.Optimizer,
                     config: TrainConfig, dataset: AmaptDataset, epoch: int, batch: int,
                     step: int, history: list[dict], partial: dict) -> None:
    payload = {"format": _CKPT_FORMAT, "version": _CKPT_VERSION,
               "model_config": model.config.to_json(), "train_config": json.dumps(
                   config.to_dict()), "dataset": json.dumps(_dataset_id(dataset)),
               "model": model.state_dict(), "optimizer": opt.state_dict(), "epoch": epoch,
               "batch": batch, "step": step, "history": json.dumps(history),
               "partial_epoch": json.dumps(partial),
               "torch_rng": torch.get_rng_state()}
    buf = io.BytesIO()
    torch.save(payload, buf)
    write_bytes_atomic(path, buf.getvalue())


def _load_checkpoint(path: Path, config: TrainConfig, dataset: AmaptDataset) -> dict:
    try:
        ck = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for a damaged file
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc})"
                              ) from None
    if not isinstance(ck, dict) or ck.get("format") != _CKPT_FORMAT or \
            ck.get("version") != _CKPT_VERSION:
        raise CheckpointError(f"{path}: not an AMAPT checkpoint of version {_CKPT_VERSION}")
    old = json.loads(ck["train_config"])
    new = config.to_dict()
    diff = sorted(k for k in new if k not in _RESUMABLE and old.get(k) != new[k])
    if diff:
        raise CheckpointError(f"{path}: cannot resume, the run differs in {', '.join(diff)}")
    if json.loads(ck["dataset"]) != _dataset_id(dataset):
        raise CheckpointError(f"{path}: cannot resume, it was trained on another data set")
    return ck


def learning_rate(config: TrainConfig, done: float) -> float:
    """The learning rate once the share ``done`` (0..1) of the run has passed."""
    if config.lr_schedule == "constant":
        return config.lr
    floor = config.lr / 50.0
    return floor + (config.lr - floor) * 0.5 * (1.0 + math.cos(math.pi * min(max(done, 0.0),
                                                                               1.0)))


def _initial_weights(model: AmaptModel, path: str) -> None:
    """Load ``path``'s weights into ``model``, which must have the same architecture."""
    src = load_model(path)
    if src.config != model.config:
        raise ValueError(f"{path}: its network ({src.config}) is not this run's "
                         f"({model.config})")
    model.load_state_dict(src.state_dict())


# --- the loop ----------------------------------------------------------------------------------
def _split(n: int, config: TrainConfig) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    perm = np.random.default_rng([config.seed, 1]).permutation(n)
    n_val = int(round(config.val_fraction * n)) if n > 1 else 0
    n_val = min(n_val, n - 1)
    return np.sort(perm[n_val:]), np.sort(perm[:n_val])


def _batch(frames: dict[str, NDArray], idx: NDArray, gaze: tuple[NDArray, NDArray] | None,
           exists: NDArray, device: torch.device):
    images = preprocess(frames["images"][idx], device=device)
    attention = mask = None
    if gaze is not None:
        g = torch.from_numpy(gaze[0][idx]).to(device)
        attention = g[:, None, :].expand(-1, g.shape[1], -1)
        mask = torch.from_numpy(gaze[1][idx]).to(device)
    batch = {k: frames[k][idx] for k in ("is_vis", "sub_vis", "position_mm", "direction")}
    batch["branch_exists"] = exists
    return images, targets_from_batch(batch, device=device, attention=attention, gaze_mask=mask)


def predict_frames(model: AmaptModel, images: NDArray[np.uint8], *, batch_size: int = 64,
                   device: torch.device | str = "cpu") -> dict[str, NDArray]:
    """Run the model on (N, H, W, 3) uint8 images: ``p_vis``, ``p_sub`` (N, A),
    ``position_mm``, ``direction`` (N, A, 3) as float32 numpy arrays."""
    was_training = model.training
    model.eval()
    parts: dict[str, list[NDArray]] = {"p_vis": [], "p_sub": [], "position_mm": [],
                                       "direction": []}
    with torch.inference_mode():
        for i in range(0, len(images), batch_size):
            out: AmaptOutput = model(preprocess(images[i:i + batch_size], device=device))
            parts["p_vis"].append(out.is_vis_prob.float().cpu().numpy())
            parts["p_sub"].append(out.sub_vis_prob.float().cpu().numpy())
            parts["position_mm"].append(out.position_mm.float().cpu().numpy())
            parts["direction"].append(out.direction.float().cpu().numpy())
    model.train(was_training)
    return {k: np.concatenate(v) for k, v in parts.items()}


def train(config: TrainConfig, dataset: AmaptDataset, out_dir: str | os.PathLike, *,
          resume: bool = False, tree: AirwayTree | None = None,
          progress: Progress | None = None,
          clock: Callable[[], float] = time.monotonic) -> TrainResult:
    """Train a new AMAPT model on ``dataset`` (or resume one) and write it into ``out_dir``.

    ``tree`` (the data set's airway tree) restricts the validation metrics to generations 0-3;
    a tree other than the one the data set's manifest names is refused (``ValueError``): its
    generations would be read for another plan's airway ids.
    ``progress(fraction, message)`` is called after every step (rank 0 only); raising from it
    stops the run (the last checkpoint stays). ``clock`` measures ``time_budget_s``.
    Raises ``FileExistsError`` when ``out_dir`` holds a checkpoint and ``resume`` is False, or
    a model or history without a checkpoint (a finished run is never overwritten);
    ``FileNotFoundError`` when ``resume`` finds no checkpoint; :class:`CheckpointError` when
    the checkpoint belongs to another run.
    """
    t_start = clock()
    sha = dataset.tree_sha256
    if tree is not None and sha is not None and tree_sha256(tree) != sha:
        raise ValueError("the airway tree given is not the one this data set was made from "
                         f"({dataset.path}); its generations would be read for another plan's "
                         "airway ids: give the data set's own tree.json, or none")
    out = Path(out_dir)
    remove_stale_temporaries(out)  # e.g. a checkpoint's, from a run killed while saving
    ckpt_path = out / CHECKPOINT
    if ckpt_path.exists() and not resume:
        raise FileExistsError(f"{ckpt_path} exists: resume the run or choose another folder")
    if not ckpt_path.exists():
        if resume:
            raise FileNotFoundError(f"{ckpt_path} not found: nothing to resume (train into a "
                                    "new folder, or resume one that holds a checkpoint)")
        finished = [out / name for name in (MODEL, HISTORY) if (out / name).exists()]
        if finished:  # a finished run (its checkpoint removed): never overwrite it
            raise FileExistsError(f"{finished[0]} exists: {out} holds a trained model; choose "
                                  "another folder")
    device, env = _setup_device(config)
    report = progress if (progress is not None and env.main) else (lambda f, m: None)

    torch.manual_seed(config.seed)
    model = AmaptModel(config.backbone, dataset.max_airways, config.d_model, config.image_size,
                       config.head_hidden)
    if config.init_weights and not (resume and ckpt_path.exists()):
        _initial_weights(model, config.init_weights)
    model = model.to(device)
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    epoch = batch0 = step = 0
    history: list[dict] = []
    sums: dict[str, float] = {}  # loss terms times frames, over the epoch so far
    n_seen = 0
    if resume and ckpt_path.exists():
        ck = _load_checkpoint(ckpt_path, config, dataset)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        epoch, batch0, step = int(ck["epoch"]), int(ck["batch"]), int(ck["step"])
        history = json.loads(ck["history"])
        partial = json.loads(ck["partial_epoch"])
        sums, n_seen = partial["sums"], int(partial["n_seen"])
        torch.set_rng_state(ck["torch_rng"])
    net = model
    if env.active:
        net = torch.nn.parallel.DistributedDataParallel(
            model, device_ids=[device.index] if device.type == "cuda" else None)

    frames = load_frames(dataset, config.image_size)
    src_hw = (dataset.camera.height, dataset.camera.width)
    gaze = (synthetic_attention(frames, src_hw, token_grid(config.image_size), config.seed)
            if config.uses_gaze else None)
    exists = dataset.branch_exists
    airways = eval_airway_mask(exists, tree)
    train_idx, val_idx = _split(len(frames["images"]), config)
    per_rank = len(train_idx) // env.world if env.active else len(train_idx)
    if per_rank < 1:
        raise ValueError(f"{len(train_idx)} training frames cannot feed {env.world} processes")
    n_batches = -(-per_rank // config.batch_size)
    total = config.epochs * n_batches
    if config.max_steps is not None:
        total = min(total, config.max_steps)
    weights = config.loss_weights
    stopped = False

    def checkpoint(e: int, b: int) -> None:
        if env.main:
            _save_checkpoint(ckpt_path, model, opt, config, dataset, e, b, step, history,
                             {"sums": sums, "n_seen": n_seen})

    while epoch < config.epochs and not stopped:
        order = np.random.default_rng([config.seed, 2, epoch]).permutation(train_idx)
        if env.active:
            order = order[env.rank::env.world][:per_rank]
        net.train()
        for b in range(batch0, n_batches):
            if config.max_steps is not None and step >= config.max_steps:  # resumed at it
                stopped, batch0 = True, b
                break
            idx = order[b * config.batch_size:(b + 1) * config.batch_size]
            images, targets = _batch(frames, idx, gaze, exists, device)
            done = step / max(total, 1)
            if config.time_budget_s:
                done = max(done, (clock() - t_start) / config.time_budget_s)
            for group in opt.param_groups:
                group["lr"] = learning_rate(config, done)
            loss = amapt_loss(net(images), targets, weights)
            opt.zero_grad(set_to_none=True)
            loss.total.backward()
            opt.step()
            step += 1
            for k, v in loss.as_floats().items():
                sums[k] = sums.get(k, 0.0) + v * len(idx)
            n_seen += len(idx)
            done = step / max(total, 1)
            if config.time_budget_s:
                done = max(done, (clock() - t_start) / config.time_budget_s)
            report(min(done, 1.0),
                   f"epoch {epoch + 1}/{config.epochs} loss {loss.total.item():.3f}")
            over = (config.max_steps is not None and step >= config.max_steps) or (
                config.time_budget_s is not None and clock() - t_start >= config.time_budget_s)
            if _any(over, env, device):
                stopped = b + 1 < n_batches or epoch + 1 < config.epochs
                batch0 = b + 1
                break
            if step % config.checkpoint_every_steps == 0:
                checkpoint(epoch, b + 1)
        else:
            batch0 = n_batches
        if batch0 >= n_batches:  # the epoch is complete: validate and record it
            record = {"epoch": epoch + 1, "step": step,
                      "train": {k: v / max(n_seen, 1) for k, v in sums.items()},
                      "train_frames": int(n_seen)}
            if env.main and len(val_idx):
                pred = predict_frames(model, frames["images"][val_idx], device=device)
                labels = {k: frames[k][val_idx] for k in ("is_vis", "sub_vis", "position_mm",
                                                           "direction")}
                record["val"] = perception_metrics(pred["p_vis"], pred["p_sub"],
                                                   pred["position_mm"], pred["direction"],
                                                   labels, airways).report()
            history.append(record)
            epoch, batch0, sums, n_seen = epoch + 1, 0, {}, 0
        if stopped or epoch >= config.epochs or epoch % config.checkpoint_every_epochs == 0:
            checkpoint(epoch, batch0)
        if env.main:
            write_json_atomic(out / HISTORY, {"config": config.to_dict(), "epochs": history},
                              indent=1)
    model_path = out / MODEL
    if env.main:
        save_model(model, model_path, half=config.half, trained_on=_trained_on(dataset, tree))
        if int8_engine() is not None:  # the int8 backbone's activation ranges, for inference
            pool = frames["images"][val_idx] if len(val_idx) else frames["images"]
            calibrate_model_file(model_path, pool)
    if env.active:
        dist.barrier()
    return TrainResult(model_path, ckpt_path, tuple(history), step, epoch, stopped,
                       clock() - t_start)
