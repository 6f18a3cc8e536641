"""AMAPT: the airway perception network, its gaze priors, training data, losses and training.

The gaze names import with numpy alone; the network and loss names (which need torch) are
imported on first use.
"""

from __future__ import annotations

import importlib

from app.pipeline.amapt import gaze as _gaze
from app.pipeline.amapt.gaze import *  # noqa: F403 - the gaze names, listed in gaze.__all__

_LAZY = {
    "AmaptConfig": "model",
    "AmaptModel": "model",
    "AmaptOutput": "model",
    "ModelFileError": "model",
    "POSITION_UNIT_MM": "model",
    "average_models": "model",
    "load_model": "model",
    "preprocess": "model",
    "read_model_config": "model",
    "read_model_tree": "model",
    "save_model": "model",
    "weights_tree_mismatch": "model",
    "token_grid": "model",
    "AmaptLoss": "losses",
    "AmaptTargets": "losses",
    "LossWeights": "losses",
    "adaptive_weight": "losses",
    "amapt_loss": "losses",
    "kl_attention": "losses",
    "resize_attention": "losses",
    "targets_from_batch": "losses",
    "AmaptPrediction": "predictor",
    "AmaptPredictor": "predictor",
    "attention_overlay": "predictor",
    "default_model_path": "predictor",
    "pitch_yaw_to": "predictor",
    "token_attention_map": "predictor",
    "TrainConfig": "train",
    "TrainResult": "train",
    "perception_metrics": "train",
}

__all__ = [*_gaze.__all__, *_LAZY]


def __getattr__(name: str):
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_LAZY))
