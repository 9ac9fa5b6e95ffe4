"""Prediction accuracy as in the paper's Table 1: minADE / minFDE over 1,000 test windows.

Protocol (paper Sec. 5.3, DESIGN.md section 4):

* windows from the *test* episodes (the 9:1 split by episode the checkpoints were trained with),
  ``--windows`` of them drawn at random with a fixed seed, the same windows for every model;
* mode-conditioned models (MTP, MTP-fc, GRU): 100 latent samples -> distinct modes (filtered: no
  destination equal to the origin, w_ij = w_ji, and by default the ego's (agent 0's) destination
  known, as in the released evaluation) -> one reconstruction per mode; MFP: its K = 3 joint
  futures; constant velocity (CV): one future;
* per window and predicted mode the displacement error is averaged over agents (and over the 25
  steps for ADE; the last step for FDE); the minimum over modes is the window's minADE / minFDE;
* mean and standard deviation over windows, and Wilcoxon signed-rank tests (two-sided,
  ``scipy.stats.wilcoxon``) of MTP's per-window errors against each other model's.

Outputs: a markdown table shaped like Table 1, then minADE by how hard the agents accelerate at the
last observed step (:func:`history_acceleration`: a model that sees only the last graph has no
acceleration in its input), a CSV, per-window errors, a figure of one window's predicted modes
against the truth, and with ``json_path`` the JSON
``{"models": {NAME: {"minADE_mean", "minADE_std", "minFDE_mean", "minFDE_std", "windows"}}, ...}``.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mtp_sumo.data.windows import Batch, DataError, WindowConfig, load_splits, read_manifest
from mtp_sumo.model.checkpoint import (Checkpoint, CheckpointError, bundled_checkpoints, load_checkpoint,
                                      payload_config, read_payload)
from mtp_sumo.predict import BatchPrediction, Predictor

TABLE_ORDER = ["MTP", "MTP-fc", "GRU", "MFP", "CV"]
#: bins (m/s^2) of :func:`history_acceleration` in the breakdown table; the first is "steady"
ACCEL_BINS_MPS2 = (0.0, 0.25, 1.0, 2.0, np.inf)


@dataclass
class ModelResult:
    name: str
    kind: str
    min_ade: np.ndarray  #: (W,) m
    min_fde: np.ndarray  #: (W,) m
    n_modes: np.ndarray  #: (W,) predicted futures per window
    mode_hit: np.ndarray | None  #: (W,) the true mode among the predicted ones (mode models only)
    checkpoint: str | None

    def summary(self) -> dict:
        return {"minADE_mean": float(self.min_ade.mean()), "minADE_std": float(self.min_ade.std()),
                "minFDE_mean": float(self.min_fde.mean()), "minFDE_std": float(self.min_fde.std()),
                "windows": int(len(self.min_ade))}


def window_errors(pred: BatchPrediction, future_xy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-window minADE, minFDE (m) and number of predicted futures.

    ``future_xy (W, n, F, 2)`` truth; every window must have at least one prediction row.
    """
    w = future_xy.shape[0]
    truth = future_xy[pred.window]
    err = np.linalg.norm(pred.trajectories - truth, axis=-1)  # (M, n, F)
    ade = err.mean(axis=(1, 2))
    fde = err[:, :, -1].mean(axis=1)
    counts = np.bincount(pred.window, minlength=w)
    if np.any(counts == 0):
        raise RuntimeError("a window has no prediction")
    order = np.argsort(pred.window, kind="stable")
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    return np.minimum.reduceat(ade[order], starts), np.minimum.reduceat(fde[order], starts), counts


def history_acceleration(past_xy: np.ndarray, step_s: float) -> np.ndarray:
    """Per window, the largest |acceleration| (m/s^2) of any agent over the last 0.3 s of the history.

    ``past_xy (W, n, P, 2)`` m. Speeds from consecutive positions; the acceleration is the change of
    speed between the step ending 3 steps before the last observed one and the step ending at it,
    over those 3 steps (over P - 2 steps for a history shorter than 5; zero for one of 2 steps or
    fewer, which shows no acceleration). Only observed positions are used.
    """
    speed = np.linalg.norm(np.diff(past_xy.astype(np.float64), axis=2), axis=-1) / step_s  # (W, n, P-1)
    span = min(3, speed.shape[2] - 1)
    if span < 1:
        return np.zeros(past_xy.shape[0])
    accel = (speed[:, :, -1] - speed[:, :, -1 - span]) / (span * step_s)
    return np.abs(accel).max(axis=1)


def accel_breakdown(report: dict) -> list[dict]:
    """minADE mean per model in bins of :func:`history_acceleration`: ``[{"bin", "windows", NAME: m}]``."""
    accel = report["history_accel_mps2"]
    rows = []
    for lo, hi in zip(ACCEL_BINS_MPS2[:-1], ACCEL_BINS_MPS2[1:]):
        sel = (accel >= lo) & (accel < hi)
        label = f"< {hi:g}" if lo == 0 else (f">= {lo:g}" if np.isinf(hi) else f"{lo:g}–{hi:g}")
        row = {"bin": label, "windows": int(sel.sum())}
        for r in _ordered(report["results"]):
            row[r.name] = float(r.min_ade[sel].mean()) if sel.any() else None
        rows.append(row)
    return rows


def _mode_hits(pred: BatchPrediction, batch: Batch) -> np.ndarray:
    w = len(batch.xy)
    same = (pred.edge_classes == batch.edge_classes[pred.window]).all(1) & \
           (pred.destinations == batch.destinations[pred.window]).all(1)
    hit = np.zeros(w, dtype=bool)
    np.logical_or.at(hit, pred.window, same)
    return hit


def resolve_checkpoints(specs: list[str], n_agents: int) -> list[Checkpoint]:
    """Checkpoint paths (or the word ``bundled``) -> loaded checkpoints that fit ``n_agents``."""
    paths: list[Path] = []
    for spec in specs:
        if spec == "bundled":
            paths.extend(bundled_checkpoints(n_agents))
        else:
            paths.append(Path(spec))
    if not paths:
        raise CheckpointError("no checkpoints given")
    return [load_checkpoint(p, n_agents=n_agents) for p in paths]


def _names(ckpts: list[Checkpoint]) -> list[str]:
    names = [c.display_name for c in ckpts]
    out = []
    for c, name in zip(ckpts, names):
        out.append(name if names.count(name) == 1 else f"{name} ({c.path.stem})")
    for k, name in enumerate(out):  # the same file name in two folders: name the folder too
        if out.count(name) > 1:
            out[k] = f"{names[k]} ({ckpts[k].path.parent.name}/{ckpts[k].path.stem})"
    return out


def select_windows(data_dir: Path, window_cfg: WindowConfig, count: int, seed: int,
                   n_agents: int | None = None) -> Batch:
    """``count`` of the test windows (a flow dataset's: its test scenes of ``n_agents`` cars), drawn with ``seed``."""
    _, splits = load_splits(data_dir, window_cfg, n_agents=n_agents)
    test = splits["test"]
    if len(test) == 0:
        raise DataError(f"{data_dir}: no test windows")
    idx = np.sort(np.random.default_rng(seed).choice(len(test), size=min(count, len(test)), replace=False))
    return test.batch(idx)


def evaluate(data_dir: Path | str, checkpoints: list[str], windows: int = 1000, samples: int = 100, seed: int = 0,
             known_ego_destination: bool = True, include_cv: bool = True, chunk: int = 250,
             progress: bool = True, latent_temperature: float = 1.0, backend: str = "fast",
             device: str = "cpu", agents: int | None = None) -> dict:
    """Run the protocol; returns ``{"results": [ModelResult], "n_agents", "batch", ...}``.

    ``agents``: the agent count of the windows. A grid dataset's episodes have their own (``agents``, if
    given, must be it); a flow dataset's windows are its test scenes of that many cars
    (:func:`~mtp_sumo.data.windows.flow_episodes`), by default the checkpoint files' agent count, or
    :data:`~mtp_sumo.data.windows.DEFAULT_FLOW_AGENTS` for ``bundled``.

    ``latent_temperature``: the mode-conditioned models' latent samples are drawn with their standard
    deviation times this (1, the paper's protocol: the model's own distribution). ``backend``: ``"fast"``
    runs MTP and MTP-fc through their compiled CPU path (as MTPnav does), ``"torch"`` in eager PyTorch.
    ``device``: where the PyTorch models run (:class:`~mtp_sumo.predict.Predictor`'s ``device``)."""
    from tqdm import tqdm

    if backend not in ("fast", "torch"):
        raise ValueError(f"--backend: must be fast or torch, got {backend!r}")
    data_dir = Path(data_dir)
    manifest = read_manifest(data_dir)
    n_agents = _n_agents(data_dir, manifest, agents, checkpoints)
    ckpts = resolve_checkpoints(checkpoints, n_agents)
    window_cfgs = {json.dumps(c.meta.get("windows", WindowConfig().to_dict()), sort_keys=True) for c in ckpts}
    if len(window_cfgs) > 1:
        raise CheckpointError("the checkpoints were trained with different window / split settings: "
                              + " vs ".join(sorted(window_cfgs)))
    window_cfg = WindowConfig(**json.loads(window_cfgs.pop()))
    batch = select_windows(data_dir, window_cfg, windows, seed, n_agents)
    if batch.xy.shape[1] != n_agents:
        raise DataError(f"{data_dir}: windows have {batch.xy.shape[1]} agents, the manifest says {n_agents}")
    p = window_cfg.past
    past, future = batch.xy[:, :, :p], batch.xy[:, :, p:]
    step_s = float((manifest.get("config") or {}).get("step_s", 0.1))
    ego = batch.destinations[:, 0] if known_ego_destination else np.full(len(batch.xy), -1)
    predictors = [(name, Predictor(c, samples=samples, seed=seed, latent_temperature=latent_temperature,
                                   fast=backend == "fast", device=device))
                  for name, c in zip(_names(ckpts), ckpts)]
    if include_cv:
        predictors.append(("CV", Predictor.constant_velocity(n_agents, p, window_cfg.future)))
    results, example = [], {}
    for name, predictor in predictors:
        parts: list[BatchPrediction] = []
        for i in tqdm(range(0, len(past), chunk), desc=f"evaluate {name}", disable=not progress, leave=False):
            sl = slice(i, i + chunk)
            part = predictor.predict_batch(past[sl], batch.origins[sl], ego[sl], heading=batch.heading[sl, :, :p])
            part.window = part.window + i
            parts.append(part)
        pred = BatchPrediction(*(np.concatenate([getattr(q, f) for q in parts]) for f in
                                 ("window", "probabilities", "trajectories", "edge_classes", "destinations",
                                  "samples_kept")))
        ade, fde, counts = window_errors(pred, future)
        hits = _mode_hits(pred, batch) if predictor.kind in ("mtp", "mtp-fc", "gru") else None
        results.append(ModelResult(name, predictor.kind, ade, fde, counts, hits,
                                   str(predictor.ckpt.path) if predictor.ckpt.path else None))
        example[name] = pred
    return {"results": results, "n_agents": n_agents, "batch": batch, "predictions": example,
            "window_config": window_cfg.to_dict(), "known_ego_destination": known_ego_destination,
            "samples": samples, "latent_temperature": latent_temperature, "seed": seed, "data": str(data_dir),
            "backends": {name: predictor.backend for name, predictor in predictors},
            "device": str(device),
            "history_accel_mps2": history_acceleration(past, step_s)}


def _n_agents(data_dir: Path, manifest: dict, agents: int | None = None, checkpoints: list[str] = ()) -> int:
    """The agent count of the evaluation: a grid dataset's own (``agents`` must agree), or for a flow dataset
    ``agents``, else the checkpoint files' common count, else the default of flow scenes."""
    from mtp_sumo.data.windows import DEFAULT_FLOW_AGENTS, is_flow_store, load_episodes

    if agents is not None and agents < 1:
        raise DataError(f"--agents: must be at least 1, got {agents}")
    if is_flow_store(data_dir):
        if agents is not None:
            return agents
        if checkpoints and "bundled" not in checkpoints:
            counts = {payload_config(p, read_payload(p)).n_agents for p in checkpoints}  # built once, below
            if len(counts) > 1:
                raise CheckpointError(f"the checkpoints are for {' and '.join(map(str, sorted(counts)))} agents; "
                                      "a flow dataset's scenes have one count: give --agents")
            return counts.pop()
        return DEFAULT_FLOW_AGENTS
    n = None
    if "n_agents" in manifest:
        n = int(manifest["n_agents"])
    cfg = manifest.get("config") or manifest.get("dataset") or {}
    if n is None and isinstance(cfg, dict) and "n_agents" in cfg:
        n = int(cfg["n_agents"])
    if n is None:
        n = load_episodes(data_dir).n_agents
    if agents is not None and agents != n:
        raise DataError(f"{data_dir}: {n}-agent episodes, but --agents {agents} (a grid dataset has its own count)")
    return n


def wilcoxon_vs_reference(results: list[ModelResult], reference: str = "mtp") -> dict[str, dict[str, float]]:
    """Two-sided Wilcoxon signed-rank p-values of the first ``reference``-kind model against every other."""
    from scipy.stats import wilcoxon

    ref = next((r for r in results if r.kind == reference), None)
    out: dict[str, dict[str, float]] = {}
    if ref is None:
        return out
    for r in results:
        if r is ref:
            continue
        entry = {}
        for metric, a, b in (("minADE", ref.min_ade, r.min_ade), ("minFDE", ref.min_fde, r.min_fde)):
            if np.allclose(a, b):
                entry[metric] = 1.0
            else:
                entry[metric] = float(wilcoxon(a, b).pvalue)
        out[r.name] = entry
    return out


def _ordered(results: list[ModelResult]) -> list[ModelResult]:
    def key(r: ModelResult) -> tuple[int, str]:
        base = r.name.split(" (")[0]
        return (TABLE_ORDER.index(base) if base in TABLE_ORDER else len(TABLE_ORDER), r.name)

    return sorted(results, key=key)


def _p(p: float | None) -> str:
    if p is None:
        return "—"
    return "<0.001" if p < 1e-3 else f"{p:.3f}"


def markdown_table(report: dict) -> str:
    """Table 1 shape for one dataset: rows models, columns minADE / minFDE (mean ± std) and Wilcoxon p."""
    results = _ordered(report["results"])
    tests = wilcoxon_vs_reference(results)
    n = report["n_agents"]
    words = {2: "Two", 3: "Three", 4: "Four"}.get(n, str(n))
    lines = [f"| {words} agents | minADE (m) ↓ | minFDE (m) ↓ | p minADE vs MTP | p minFDE vs MTP | modes/window |",
             "|---|---|---|---|---|---|"]
    for r in results:
        s = r.summary()
        t = tests.get(r.name, {})
        name = f"**{r.name}**" if r.kind == "mtp" else r.name
        lines.append(f"| {name} | {s['minADE_mean']:.3f} ± {s['minADE_std']:.3f} | "
                     f"{s['minFDE_mean']:.3f} ± {s['minFDE_std']:.3f} | {_p(t.get('minADE'))} | "
                     f"{_p(t.get('minFDE'))} | {r.n_modes.mean():.1f} |")
    w = len(results[0].min_ade) if results else 0
    ego = "known ego (agent 0) destination" if report["known_ego_destination"] else "no ego destination"
    lines.append("")
    temperature = report["latent_temperature"]
    drawn = "" if temperature == 1.0 else f" (std x {temperature:g})"
    lines.append(f"{w} test windows of {report['data']}; {report['samples']} latent samples{drawn}, distinct modes, {ego}; "
                 f"mean ± std over windows; two-sided Wilcoxon signed-rank tests against MTP.")
    lines += ["", breakdown_table(report)]
    return "\n".join(lines)


def breakdown_table(report: dict) -> str:
    """minADE (m) by the largest |acceleration| of an agent at the end of the history (markdown)."""
    rows = accel_breakdown(report)
    names = [r.name for r in _ordered(report["results"])]
    lines = ["| max agent acceleration, last 0.3 s observed (m/s²) | windows | " + " | ".join(names) + " |",
             "|---|---|" + "---|" * len(names)]
    for row in rows:
        vals = ["—" if row[n] is None else f"{row[n]:.3f}" for n in names]
        lines.append(f"| {row['bin']} | {row['windows']} | " + " | ".join(vals) + " |")
    lines += ["", "minADE (m) per bin. A model that sees only the last graph (MTP-fc) has no acceleration in its "
              "input; the bins show whether the others' history helps where it would matter."]
    return "\n".join(lines)


def write_outputs(report: dict, out_dir: Path | str, json_path: Path | str | None = None,
                  figure: bool = True) -> dict[str, Path]:
    """Write table.md, table.csv, per_window.csv, example.png under ``out_dir`` and the JSON if asked."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    results = _ordered(report["results"])
    tests = wilcoxon_vs_reference(results)
    written: dict[str, Path] = {}
    md = out_dir / "table.md"
    md.write_text(markdown_table(report) + "\n")
    written["table"] = md
    csv_path = out_dir / "table.csv"
    with csv_path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["model", "n_agents", "minADE_mean", "minADE_std", "minFDE_mean", "minFDE_std", "windows",
                    "p_minADE_vs_MTP", "p_minFDE_vs_MTP", "modes_per_window", "true_mode_hit_rate", "checkpoint"])
        for r in results:
            s = r.summary()
            t = tests.get(r.name, {})
            w.writerow([r.name, report["n_agents"], f"{s['minADE_mean']:.6f}", f"{s['minADE_std']:.6f}",
                        f"{s['minFDE_mean']:.6f}", f"{s['minFDE_std']:.6f}", s["windows"],
                        "" if "minADE" not in t else f"{t['minADE']:.3g}",
                        "" if "minFDE" not in t else f"{t['minFDE']:.3g}", f"{r.n_modes.mean():.3f}",
                        "" if r.mode_hit is None else f"{r.mode_hit.mean():.4f}", r.checkpoint or ""])
    written["csv"] = csv_path
    per = out_dir / "per_window.csv"
    batch = report["batch"]
    with per.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["episode_id", "start_step", "model", "minADE_m", "minFDE_m", "modes", "history_accel_mps2"])
        accel = report["history_accel_mps2"]
        for r in results:
            for i in range(len(r.min_ade)):
                w.writerow([int(batch.episode_ids[i]), int(batch.starts[i]), r.name, f"{r.min_ade[i]:.5f}",
                            f"{r.min_fde[i]:.5f}", int(r.n_modes[i]), f"{accel[i]:.3f}"])
    written["per_window"] = per
    if json_path is not None:
        jp = Path(json_path)
        jp.parent.mkdir(parents=True, exist_ok=True)
        payload = {"models": {r.name: r.summary() for r in results},
                   "wilcoxon_vs_MTP": tests,
                   "details": {"n_agents": report["n_agents"], "data": report["data"], "samples": report["samples"],
                               "latent_temperature": report["latent_temperature"],
                               "backends": report["backends"], "device": report["device"],
                               "seed": report["seed"], "known_ego_destination": report["known_ego_destination"],
                               "window_config": report["window_config"],
                               "modes_per_window": {r.name: float(r.n_modes.mean()) for r in results},
                               "true_mode_hit_rate": {r.name: float(r.mode_hit.mean()) for r in results
                                                      if r.mode_hit is not None},
                               "minADE_by_history_accel": accel_breakdown(report)}}
        jp.write_text(json.dumps(payload, indent=2) + "\n")
        written["json"] = jp
    if figure:
        written["figure"] = plot_example(report, out_dir / "example.png")
    return written


def pick_example(report: dict) -> int:
    """A window where the agents move and MTP predicts several modes, preferring one where every agent
    is near the centre when the prediction starts (where the modes differ); else the first moving
    window, else window 0."""
    res = next((r for r in report["results"] if r.kind == "mtp"), None)
    batch = report["batch"]
    p = report["window_config"]["past"]
    moving = np.linalg.norm(batch.xy[:, :, -1] - batch.xy[:, :, 0], axis=-1).min(1) > 5.0
    near = np.linalg.norm(batch.xy[:, :, p - 1], axis=-1).max(1) < 25.0  # m from the centre
    if res is not None:
        for pool in (moving & near, moving):
            good = np.flatnonzero((res.n_modes >= 2) & pool)
            if len(good):
                return int(good[len(good) // 2] if len(good) >= 3 else good[np.argmax(res.n_modes[good])])
    idx = np.flatnonzero(moving)
    return int(idx[0]) if len(idx) else 0


def plot_example(report: dict, path: Path, window: int | None = None) -> Path:
    """One window: history, true future, and MTP's (else the first model's) predicted modes."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    batch = report["batch"]
    i = pick_example(report) if window is None else window
    results = _ordered(report["results"])
    ref = next((r for r in results if r.kind == "mtp"), results[0])
    pred: BatchPrediction = report["predictions"][ref.name]
    rows = np.flatnonzero(pred.window == i)
    p = report["window_config"]["past"]
    xy = batch.xy[i]
    fig, ax = plt.subplots(figsize=(8.0, 6.5))
    for lane in (-3.2, 3.2):
        ax.axhline(lane, color="0.85", lw=0.8, zorder=0)
        ax.axvline(lane, color="0.85", lw=0.8, zorder=0)
    colours = plt.cm.tab10(np.arange(10))
    cmap = plt.cm.viridis
    for a in range(xy.shape[0]):
        c = colours[a % 10]
        ax.plot(xy[a, :p, 0], xy[a, :p, 1], "-", color=c, lw=2.5, label=f"agent {a} history")
        ax.plot(xy[a, p - 1:, 0], xy[a, p - 1:, 1], "--", color="k", lw=1.5)
    probs = pred.probabilities[rows]
    for rank, r in enumerate(rows):
        c = cmap(rank / max(len(rows) - 1, 1))
        label = f"mode {rank + 1}: p={pred.probabilities[r]:.2f}"
        for a in range(xy.shape[0]):
            ax.plot(pred.trajectories[r, a, :, 0], pred.trajectories[r, a, :, 1], "-", color=c,
                    lw=1.0 + 2.0 * float(pred.probabilities[r]) / max(float(probs.max()), 1e-9), alpha=0.85,
                    label=label if a == 0 else None)
    ax.plot([], [], "--", color="k", label="true future")
    ax.set_aspect("equal")
    allxy = np.concatenate([xy.reshape(-1, 2), pred.trajectories[rows].reshape(-1, 2)])
    lo, hi = allxy.min(0) - 5, allxy.max(0) + 5
    ax.set_xlim(lo[0], hi[0])
    ax.set_ylim(lo[1], hi[1])
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ade = ref.min_ade[i]
    ax.set_title(f"{ref.name}: episode {int(batch.episode_ids[i])}, step {int(batch.starts[i])}; "
                 f"{len(rows)} modes, minADE {ade:.2f} m", fontsize=9)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))  # outside: the modes stay visible
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
