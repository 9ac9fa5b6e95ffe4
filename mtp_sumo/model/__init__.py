"""Models of the prediction benchmark: MTP and its baselines (see :mod:`mtp_sumo.model.mtp`,
:mod:`mtp_sumo.model.baselines`), dense batched graph blocks (:mod:`mtp_sumo.model.graph`) and
checkpoints (:mod:`mtp_sumo.model.checkpoint`).

``build_modules(config)`` returns the named modules of one model kind:

* ``mtp``, ``mtp-fc``, ``gru``: ``{"trajectory": mode-conditioned reconstruction, "mode": mode predictor}``
* ``mfp``: ``{"mfp": MFP}``; ``cv``: ``{}`` (constant velocity has no parameters)
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from mtp_sumo.model.kinds import DISPLAY_NAMES, MODEL_KINDS

if TYPE_CHECKING:  # torch is imported only when a model is built (keeps `mtp-sumo --help` fast)
    from torch import nn

    from mtp_sumo.model.mtp import ModelConfig


def build_modules(config: "ModelConfig") -> "dict[str, nn.Module]":
    from mtp_sumo.model.baselines import MFP, GRUModePredictor, GRUTrajectory
    from mtp_sumo.model.mtp import MTPModePredictor, MTPTrajectory

    if config.kind == "mtp":
        return {"trajectory": MTPTrajectory(config, recurrent=True), "mode": MTPModePredictor(config, recurrent=True)}
    if config.kind == "mtp-fc":
        return {"trajectory": MTPTrajectory(config, recurrent=False),
                "mode": MTPModePredictor(config, recurrent=False)}
    if config.kind == "gru":
        return {"trajectory": GRUTrajectory(config), "mode": GRUModePredictor(config)}
    if config.kind == "mfp":
        return {"mfp": MFP(config)}
    if config.kind == "cv":
        return {}
    raise ValueError(f"unknown model kind {config.kind!r}")


__all__ = ["DISPLAY_NAMES", "MODEL_KINDS", "build_modules"]
