"""Training of MTP, MTP-fc, GRU and MFP on a dataset store: one flat loop.

    windows (train / val / test by episode; a flow dataset's scenes of the set's agent count, one window
    each) -> normalisation from the training windows (or a checkpoint's, with ``init``)
    -> every step: a batch of 200 windows -> losses -> backward -> clip 1.0 -> Adam (lr 1e-3)
    -> every ``eval_every`` steps: validation losses; the best weights of each module are kept
    -> ``out`` (best weights + config, small) and ``out.last.pt`` (optimiser state, to resume)

Mode-conditioned models (mtp, mtp-fc, gru) train their trajectory reconstruction (MSE, the
ground-truth mode as input, student forcing) and their mode predictor (cross-entropy +
beta * KL, the whole window as input) side by side, each with its own optimiser; the best
validation step is kept separately for each. MFP trains with its EM-like loss.

Batches are a function of the step alone (a seeded permutation per epoch), so a resumed run
sees the same batches as an uninterrupted one.

``device``: the modules and batches move there (the weights are drawn on the CPU first, so every
device starts from the same ones); what is saved is on the CPU, so a checkpoint trained on a GPU
loads on a machine without one. The same weights come out again only on the same device.
"""

from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import torch

from mtp_sumo.data.windows import (DATASET_ID_STRIDE, Batch, DataError, WindowConfig, data_dirs, load_splits,
                                   normalisation_stats, read_manifest)
from mtp_sumo.model import build_modules
from mtp_sumo.model.checkpoint import CheckpointError, load_checkpoint, read_payload, save_checkpoint
from mtp_sumo.model.mtp import MODEL_KINDS, ModelConfig


@dataclass(frozen=True)
class TrainConfig:
    """Training options (the paper's: Adam, lr 1e-3, clip 1.0, batch 200; DESIGN.md sizes).

    Attributes:
        model: "mtp", "mtp-fc", "gru" or "mfp". steps: optimiser steps. batch_size: windows per step.
        lr: Adam learning rate; lr_schedule "constant" or "cosine" (to ``lr_final`` over ``steps``).
        clip: gradient-norm clip per module. eval_every: steps between validations.
        val_windows: validation windows (from the validation episodes). seed: weights, batches, noise.
        threads: torch CPU threads. hidden/recurrent/latent/beta: model sizes. max_train_windows: if
        set, train on a fixed random subset of that many training windows. data_repeats: with several
        dataset folders, how many times each one's training windows enter an epoch (one per folder, in
        order; None: once each), to weight a folder (the bundled cross, say) against the others.
        agents: the agent count of the training set (a flow dataset's scenes have it; every grid dataset
        must have it); None: the grid datasets' own, else 3 (:func:`~mtp_sumo.data.windows.load_splits`).
        init: a checkpoint to start from (fine-tuning): its weights, sizes and normalisation replace the
        freshly drawn ones (``hidden`` ... ``beta`` are then unused); it must be of ``model``'s kind and the
        data's agent count. A resumed run continues from its own state instead.
    """

    model: str = "mtp"
    steps: int = 3000
    batch_size: int = 200
    lr: float = 1e-3
    lr_schedule: str = "constant"
    lr_final: float = 1e-4
    clip: float = 1.0
    eval_every: int = 250
    val_windows: int = 2000
    seed: int = 0
    threads: int = 1
    hidden: int = 30
    recurrent: int = 20
    latent: int = 20
    beta: float = 8.0
    max_train_windows: int | None = None
    data_repeats: tuple[int, ...] | None = None
    agents: int | None = None
    init: str | None = None

    def __post_init__(self) -> None:
        if self.agents is not None and self.agents < 1:
            raise ValueError(f"--agents: must be at least 1, got {self.agents}")
        if self.data_repeats is not None:
            object.__setattr__(self, "data_repeats", tuple(int(r) for r in self.data_repeats))
            if any(r < 1 for r in self.data_repeats):
                raise ValueError(f"--data-repeat: every repeat must be at least 1, got {list(self.data_repeats)}")
        if self.model not in MODEL_KINDS:
            raise ValueError(f"--model: unknown model {self.model!r} (choose from {', '.join(MODEL_KINDS)})")
        if self.lr_schedule not in ("constant", "cosine"):
            raise ValueError(f"--lr-schedule: must be constant or cosine, got {self.lr_schedule!r}")
        for name in ("steps", "batch_size", "eval_every", "val_windows", "threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')}: must be at least 1")

    def lr_at(self, step: int) -> float:
        if self.lr_schedule == "constant":
            return self.lr
        frac = min(step / max(self.steps, 1), 1.0)
        return self.lr_final + 0.5 * (self.lr - self.lr_final) * (1.0 + math.cos(math.pi * frac))


def to_tensors(batch: Batch, device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
    return {name: torch.from_numpy(getattr(batch, name)).to(device)
            for name in ("xy", "heading", "edge_classes", "destinations")}


def _on_cpu(value):
    """``value`` (tensors in dicts, lists and tuples) with every tensor on the CPU: what a checkpoint holds."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu()
    if isinstance(value, dict):
        return {k: _on_cpu(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(_on_cpu(v) for v in value)
    return value


def module_losses(modules: dict[str, torch.nn.Module], kind: str, t: dict[str, torch.Tensor]
                  ) -> tuple[dict[str, torch.Tensor], dict[str, float]]:
    """Loss per module name and metrics for one batch."""
    if kind == "mfp":
        loss, metrics = modules["mfp"].loss(t["xy"], t["heading"])
        return {"mfp": loss}, {"mfp_loss": loss.item(), **metrics}
    traj_loss, pred = modules["trajectory"].loss(t["xy"], t["edge_classes"], t["destinations"])
    mode_loss, metrics = modules["mode"].loss(t["xy"], t["edge_classes"], t["destinations"])
    past = modules["trajectory"].cfg.past
    with torch.no_grad():
        ade = torch.linalg.norm(pred - t["xy"][:, :, past:], dim=-1).mean()
    return ({"trajectory": traj_loss, "mode": mode_loss},
            {"trajectory_mse": traj_loss.item(), "ade_true_mode_m": ade.item(), "mode_loss": mode_loss.item(),
             **metrics})


class BatchSchedule:
    """Windows of step ``k``: slice ``k`` of a per-epoch seeded permutation of the training windows."""

    def __init__(self, n: int, batch_size: int, seed: int):
        self.n, self.batch_size, self.seed = n, batch_size, seed
        self._epoch, self._perm = -1, None

    def _permutation(self, epoch: int) -> np.ndarray:
        if epoch != self._epoch:
            self._epoch = epoch
            self._perm = np.random.default_rng([self.seed, epoch]).permutation(self.n)
        return self._perm

    def indices(self, step: int) -> np.ndarray:
        start = step * self.batch_size
        out = []
        while len(out) < self.batch_size:
            epoch, offset = divmod(start + len(out), self.n)
            perm = self._permutation(epoch)
            out.extend(perm[offset:offset + self.batch_size - len(out)].tolist())
        return np.sort(np.array(out, dtype=np.int64))


def _dataset_meta(data_dir: Path) -> dict:
    manifest = read_manifest(data_dir)
    keep = {}
    for k, v in manifest.items():
        text = repr(v)
        if len(text) <= 4000:
            keep[k] = v
    return {"path": str(data_dir), "manifest": keep}


def last_path(out: Path) -> Path:
    return out.with_name(out.name + ".last.pt")


def card_path(out: Path) -> Path:
    return out.with_suffix(".json")


def training_record(meta: dict) -> dict:
    """A checkpoint's meta as a card's training record: the exact command, the dataset configs, the training
    summary and its validation history; a fine-tuned model's record holds its starting checkpoint's under
    ``init`` (recursively), so the card says everything that made the weights."""
    def block(dataset: dict) -> dict:
        manifest = dataset["manifest"]
        return {"path": dataset["path"],
                **{k: manifest[k] for k in ("config", "config_hash", "limit", "grid_size", "selected",
                                            "episodes", "pruned_collisions", "timeouts") if k in manifest}}

    # one dataset: its block under "dataset"; a family of several: the first under "dataset", all under "datasets"
    family = meta.get("datasets", [])
    return {"command": meta["train"]["command"], "dataset": block(meta["dataset"]),
            **({"datasets": [block(d) for d in family]} if len(family) > 1 else {}),
            "windows": meta["windows"],
            "train": {k: v for k, v in meta["train"].items() if k != "history"},
            "validation_history": meta["train"]["history"],
            **({"init": {"checkpoint": meta["init"]["checkpoint"], **training_record(meta["init"]["meta"])}}
               if "init" in meta else {})}


def write_card(out: Path, mcfg: ModelConfig, meta: dict) -> Path:
    """``OUT.json`` beside the checkpoint: the exact command, the dataset config, sizes, training record."""
    record = training_record(meta)
    card = {"checkpoint": out.name, "model": mcfg.kind, "n_agents": mcfg.n_agents,
            "command": record.pop("command"), "dataset": record.pop("dataset"),
            **({"datasets": record.pop("datasets")} if "datasets" in record else {}),
            "model_config": mcfg.to_dict(), **record}
    path = card_path(out)
    path.write_text(json.dumps(card, indent=2) + "\n")
    return path


def train(data_dir: Path | str | Sequence[Path | str], out: Path | str, cfg: TrainConfig, resume: bool = False,
          progress: bool = True, command: str | None = None, log: Callable[[str], None] | None = None,
          device: torch.device | str = "cpu") -> dict:
    """Train one model; returns a summary dict (also stored as the checkpoint's ``meta["train"]``).

    ``data_dir``: one dataset folder, or several (a family of junctions; :func:`~mtp_sumo.data.windows.load_splits`
    splits each on its own and joins them). ``device``: where the modules and batches live (a
    ``torch.device`` or its name; :func:`mtp_sumo.model.resolve_device` turns ``auto`` into one)."""
    from tqdm import tqdm

    dirs, out, device = data_dirs(data_dir), Path(out), torch.device(device)
    if cfg.data_repeats is not None and len(cfg.data_repeats) != len(dirs):  # before minutes of loading
        raise ValueError(f"--data-repeat: {len(cfg.data_repeats)} repeats for {len(dirs)} dataset folders "
                         "(one per --data folder)")
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    write = log or (lambda s: tqdm.write(s))
    window_cfg = WindowConfig()
    init = None
    if cfg.init is not None:  # before minutes of loading: a missing or foreign file is one line now
        init = load_checkpoint(cfg.init, n_agents=cfg.agents, kind=cfg.model)
    episodes, splits = load_splits(dirs, window_cfg, n_agents=cfg.agents)
    train_w, val_w = splits["train"], splits["val"]
    if len(train_w) == 0 or len(val_w) == 0:
        raise DataError(f"{', '.join(map(str, dirs))}: {len(train_w)} training and {len(val_w)} validation windows; need both "
                        f"(episodes of at least {window_cfg.length} steps, and enough episodes to split)")
    norm = normalisation_stats(train_w, seed=cfg.seed)
    mcfg = ModelConfig(kind=cfg.model, n_agents=episodes.n_agents, past=window_cfg.past, future=window_cfg.future,
                       pos_scale=norm["pos_scale"], disp_scale=norm["disp_scale"], hidden=cfg.hidden,
                       recurrent=cfg.recurrent, latent=cfg.latent, beta=cfg.beta)
    modules = build_modules(mcfg)
    if init is not None:
        init.check_fits(episodes.n_agents, cfg.model, what="the training set")
        if init.config.past != window_cfg.past or init.config.future != window_cfg.future:
            raise CheckpointError(f"{cfg.init}: trained on windows of {init.config.past} + {init.config.future} "
                                  f"steps, training cuts {window_cfg.past} + {window_cfg.future}")
        mcfg = init.config  # its normalisation: the weights mean nothing with another
        modules = build_modules(mcfg)
        for k, m in modules.items():
            m.load_state_dict(init.modules[k].state_dict())
    modules = {k: m.to(device) for k, m in modules.items()}
    optims = {k: torch.optim.Adam(m.parameters(), lr=cfg.lr) for k, m in modules.items()}
    train_rows = np.arange(len(train_w))
    if cfg.max_train_windows is not None and cfg.max_train_windows < len(train_w):
        train_rows = np.sort(np.random.default_rng([cfg.seed, 7]).choice(len(train_w), cfg.max_train_windows,
                                                                          replace=False))
    if cfg.data_repeats is not None:
        folder = episodes.episode_ids[train_w.rows[train_rows]] // DATASET_ID_STRIDE  # each window's --data folder
        train_rows = np.repeat(train_rows, np.asarray(cfg.data_repeats, dtype=np.int64)[folder])
    schedule = BatchSchedule(len(train_rows), cfg.batch_size, cfg.seed)
    val_idx = np.sort(np.random.default_rng([cfg.seed, 11]).choice(len(val_w), min(cfg.val_windows, len(val_w)),
                                                                    replace=False))
    val_batch = to_tensors(val_w.batch(val_idx), device)

    step, elapsed = 0, 0.0
    best = {k: math.inf for k in modules}
    best_state = {k: {n: v.clone() for n, v in m.state_dict().items()} for k, m in modules.items()}
    history: list[dict] = []
    resume_file = last_path(out)
    if resume and resume_file.is_file():
        payload = read_payload(resume_file)
        prev = ModelConfig.from_dict(payload["config"])
        if prev.kind != mcfg.kind or prev.n_agents != mcfg.n_agents:
            raise CheckpointError(f"{resume_file}: cannot resume a {prev.kind!r} {prev.n_agents}-agent run as a "
                                  f"{mcfg.kind!r} {mcfg.n_agents}-agent one")
        r = payload["resume"]
        saved_cfg, now_cfg = r["train_config"], asdict(cfg)
        changed = sorted(k for k in saved_cfg.keys() | now_cfg.keys() if saved_cfg.get(k) != now_cfg.get(k))
        if changed:  # a key only one side has (an option added since) counts only if its value is set
            write(f"resume: options changed since the saved run: {', '.join(changed)}")
        if r.get("device", "cpu") != str(device):
            write(f"resume: the saved run trained on {r.get('device', 'cpu')}, this one trains on {device}")
        mcfg = prev  # keep the saved normalisation
        modules = build_modules(mcfg)
        for k, m in modules.items():
            m.load_state_dict(payload["state"][k])
            m.to(device)
        optims = {k: torch.optim.Adam(m.parameters(), lr=cfg.lr) for k, m in modules.items()}
        for k, o in optims.items():
            o.load_state_dict(r["optim"][k])
        best_state = r["best_state"]
        best = {k: float(v) for k, v in r["best"].items()}
        step, elapsed, history = int(r["step"]), float(r["elapsed_s"]), list(payload["meta"]["train"]["history"])
        torch.set_rng_state(r["torch_rng"])
        if device.type == "cuda" and "cuda_rng" in r:
            torch.cuda.set_rng_state(r["cuda_rng"], device)
        write(f"resumed {resume_file} at step {step}")
    elif resume:
        write(f"resume: no {resume_file}, starting from scratch")

    def summary() -> dict:
        return {"config": asdict(cfg), "command": command, "device": str(device), "steps_done": step, "train_seconds": round(elapsed, 1),
                "windows_per_s": round(step * cfg.batch_size / elapsed, 1) if elapsed > 0 else None,
                "train_windows": int(len(train_rows)), "val_windows": int(len(val_idx)),
                "test_windows": int(len(splits["test"])),
                "test_episodes": int(len(np.unique(episodes.episode_ids[splits["test"].rows]))),
                "best_val": best, "history": history}

    def meta() -> dict:
        datasets = [_dataset_meta(d) for d in dirs]
        return {"windows": window_cfg.to_dict(), "dataset": datasets[0],
                **({"datasets": datasets} if len(datasets) > 1 else {}), "train": summary(),
                **({"init": {"checkpoint": Path(cfg.init).name, "meta": init.meta}} if init is not None else {})}

    def save(final: bool) -> None:
        best_modules = build_modules(mcfg)
        for k, m in best_modules.items():
            m.load_state_dict(best_state[k])
        save_checkpoint(out, mcfg, best_modules, meta())
        extra = {"resume": {"optim": _on_cpu({k: o.state_dict() for k, o in optims.items()}), "step": step,
                            "elapsed_s": elapsed, "best": best, "best_state": _on_cpu(best_state),
                            "train_config": asdict(cfg), "torch_rng": torch.get_rng_state(), "device": str(device),
                            **({"cuda_rng": torch.cuda.get_rng_state(device)} if device.type == "cuda" else {})}}
        save_checkpoint(resume_file, mcfg, modules, meta(), extra)
        write_card(out, mcfg, meta())

    def validate() -> dict[str, float]:
        for m in modules.values():
            m.eval()
        # the validation's noise comes from its own seed and leaves the training's random state as it was
        with torch.no_grad(), torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
            torch.manual_seed(cfg.seed + 1)
            losses, metrics = {}, {}
            for i in range(0, len(val_idx), 500):
                part = {k: v[i:i + 500] for k, v in val_batch.items()}
                l, mt = module_losses(modules, mcfg.kind, part)
                w = part["xy"].shape[0] / len(val_idx)
                for k, v in l.items():
                    losses[k] = losses.get(k, 0.0) + w * float(v)
                for k, v in mt.items():
                    metrics[k] = metrics.get(k, 0.0) + w * v
        for m in modules.values():
            m.train()
        return {**{f"val_{k}": v for k, v in losses.items()}, **{f"val_{k}": v for k, v in metrics.items()}}

    bar = tqdm(total=cfg.steps, initial=step, disable=not progress, desc=f"train {mcfg.kind}", unit="step",
               dynamic_ncols=True, file=sys.stderr)
    running: dict[str, float] = {}
    for m in modules.values():
        m.train()
    while step < cfg.steps:
        t0 = time.perf_counter()
        lr = cfg.lr_at(step)
        for o in optims.values():
            for g in o.param_groups:
                g["lr"] = lr
        batch = to_tensors(train_w.batch(train_rows[schedule.indices(step)]), device)
        losses, metrics = module_losses(modules, mcfg.kind, batch)
        for o in optims.values():
            o.zero_grad(set_to_none=True)
        sum(losses.values()).backward()
        for k, m in modules.items():
            torch.nn.utils.clip_grad_norm_(m.parameters(), cfg.clip)
            optims[k].step()
        step += 1
        elapsed += time.perf_counter() - t0
        for k, v in metrics.items():
            running[k] = 0.95 * running.get(k, v) + 0.05 * v
        bar.update(1)
        bar.set_postfix({k: f"{v:.3g}" for k, v in running.items() if k in
                         ("trajectory_mse", "ade_true_mode_m", "mode_loss", "mfp_loss", "min_ade_m")})
        if step % cfg.eval_every == 0 or step == cfg.steps:
            val = validate()
            improved = []
            for k in modules:
                v = val[f"val_{k}"]
                if v < best[k]:
                    best[k] = v
                    best_state[k] = {n: t.detach().clone() for n, t in modules[k].state_dict().items()}
                    improved.append(k)
            history.append({"step": step, "elapsed_s": round(elapsed, 1), "lr": lr,
                            **{k: round(v, 5) for k, v in running.items()}, **{k: round(v, 5) for k, v in val.items()}})
            save(final=step == cfg.steps)
            write(f"step {step}/{cfg.steps} {elapsed:.0f}s " + " ".join(f"{k}={v:.4g}" for k, v in val.items())
                  + (f"  best: {', '.join(improved)}" if improved else ""))
    bar.close()
    if not history:  # resumed a finished run
        save(final=True)
    return summary()
