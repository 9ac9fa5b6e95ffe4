"""Checkpoints that carry their own config and rebuild alone.

A checkpoint is a ``torch.save``d dict of plain values and tensors only, so it loads with
``torch.load(path, weights_only=True)``:

    {"format": "mtp_sumo.checkpoint", "version": 1,
     "config": ModelConfig as a dict (kind, agent count, sizes, normalisation),
     "state": {module name: state dict},      # "trajectory" + "mode", or "mfp"
     "meta": {"windows": WindowConfig, "dataset": ..., "train": ...}}   # JSON-like

Training's resume file (``<out>.last.pt``) adds ``"resume"``: optimiser states, step, RNG state.
Bundled checkpoints live in ``mtp_sumo/models/`` as ``<kind>-<n>agents.pt`` with a JSON beside each
(dataset config, exact command, results).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import torch
from torch import nn

from mtp_sumo.atomic import atomic_path
from mtp_sumo.errors import UserError
from mtp_sumo.model import build_modules
from mtp_sumo.model.mtp import DISPLAY_NAMES, MODEL_KINDS, ModelConfig

FORMAT = "mtp_sumo.checkpoint"
VERSION = 1
BUNDLED_DIR = Path(__file__).resolve().parent.parent / "models"


class CheckpointError(UserError, ValueError):
    """A checkpoint that is missing, unreadable, or does not fit the data / the model asked for."""


@dataclass
class Checkpoint:
    """A loaded checkpoint: its config, rebuilt modules (eval mode) and metadata."""

    config: ModelConfig
    modules: dict[str, nn.Module]
    meta: dict = field(default_factory=dict)
    path: Path | None = None
    #: inference state built from the weights on first use (the compiled path, or why it failed)
    inference: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def kind(self) -> str:
        return self.config.kind

    @property
    def n_agents(self) -> int:
        return self.config.n_agents

    @property
    def display_name(self) -> str:
        return DISPLAY_NAMES.get(self.kind, self.kind)

    def check_fits(self, n_agents: int | None = None, kind: str | tuple[str, ...] | None = None,
                   what: str = "the data") -> None:
        """Raise :class:`CheckpointError` if the agent count or the model kind does not match."""
        name = str(self.path) if self.path else "checkpoint"
        if n_agents is not None and n_agents != self.n_agents:
            raise CheckpointError(f"{name} was trained for {self.n_agents} agents, but {what} has {n_agents} agents")
        if kind is not None:
            kinds = (kind,) if isinstance(kind, str) else tuple(kind)
            if self.kind not in kinds:
                raise CheckpointError(f"{name} holds a {self.kind!r} model, expected {' or '.join(map(repr, kinds))}")


def save_checkpoint(path: Path | str, config: ModelConfig, modules: dict[str, nn.Module], meta: dict,
                    extra: dict | None = None) -> Path:
    """Write atomically (:func:`mtp_sumo.atomic.atomic_path`). ``meta`` must be JSON-like; ``extra`` is merged
    at the top."""
    path = Path(path)
    payload = {"format": FORMAT, "version": VERSION, "config": config.to_dict(),
               "state": {name: {k: v.detach().cpu().clone() for k, v in m.state_dict().items()}
                         for name, m in modules.items()},
               "meta": json.loads(json.dumps(meta))}
    if extra:
        payload.update(extra)
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def read_payload(path: Path | str) -> dict:
    """``torch.load(path, weights_only=True)`` with one-line errors for missing or foreign files."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: no such checkpoint")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any unreadable file is one message
        raise CheckpointError(f"{path}: not a readable checkpoint ({type(exc).__name__}: "
                              f"{' '.join(str(exc).split())[:200]})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path}: not an mtp-sumo checkpoint (no format marker {FORMAT!r})")
    if payload.get("version") != VERSION:
        raise CheckpointError(f"{path}: checkpoint version {payload.get('version')} is not supported "
                              f"(this mtp-sumo reads version {VERSION})")
    return payload


def payload_config(path: Path | str, payload: dict) -> ModelConfig:
    """The model config of a checkpoint's payload (:func:`read_payload`); a bad one is a one-line error."""
    try:
        return ModelConfig.from_dict(payload["config"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"{path}: bad model config ({exc})") from None


def load_checkpoint(path: Path | str, n_agents: int | None = None, kind: str | tuple[str, ...] | None = None
                    ) -> Checkpoint:
    """Rebuild the model of a checkpoint; check it fits ``n_agents`` / ``kind`` when given."""
    path = Path(path)
    payload = read_payload(path)
    config = payload_config(path, payload)
    ckpt = Checkpoint(config, {}, payload.get("meta", {}), path)
    ckpt.check_fits(n_agents, kind)
    modules = build_modules(config)
    state = payload.get("state", {})
    for name, module in modules.items():
        if name not in state:
            raise CheckpointError(f"{path}: the {config.kind!r} checkpoint has no {name!r} weights")
        try:
            module.load_state_dict(state[name])
        except RuntimeError as exc:
            raise CheckpointError(f"{path}: the {name!r} weights do not fit the config "
                                  f"({' '.join(str(exc).split())[:200]})") from None
        module.eval()
    ckpt.modules = modules
    return ckpt


def bundled_checkpoints(n_agents: int, kinds: tuple[str, ...] = MODEL_KINDS) -> list[Path]:
    """The bundled checkpoints for ``n_agents`` (MTP first), raising if there is no MTP among them."""
    found = [BUNDLED_DIR / f"{k}-{n_agents}agents.pt" for k in kinds]
    found = [p for p in found if p.is_file()]
    if not any(p.name.startswith("mtp-") and not p.name.startswith("mtp-fc") for p in found):
        raise CheckpointError(f"no bundled MTP model for {n_agents} agents in {BUNDLED_DIR}")
    return found


def bundled_mtp(n_agents: int) -> Path:
    """Path of the bundled MTP checkpoint (trajectory + mode predictor) for ``n_agents``."""
    path = BUNDLED_DIR / f"mtp-{n_agents}agents.pt"
    if not path.is_file():
        raise CheckpointError(f"no bundled MTP model for {n_agents} agents (looked for {path})")
    return path
