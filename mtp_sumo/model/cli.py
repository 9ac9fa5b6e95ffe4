"""The ``train`` and ``evaluate-prediction`` verbs of ``mtp-sumo``.

``add_parsers(subparsers)`` registers both on the main parser's subparsers. Each handler
returns an exit status; a user error (missing data, a checkpoint that does not fit) is one line
on stderr and status 2.
"""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from mtp_sumo.model import DEVICE_CHOICES
from mtp_sumo.model.kinds import MODEL_KINDS


def _error(exc: Exception) -> int:
    print(f"mtp-sumo: error: {exc}", file=sys.stderr)
    return 2


def _command_line(argv_prefix: str = "mtp-sumo") -> str:
    args = sys.argv[1:] if sys.argv and Path(sys.argv[0]).name in ("mtp-sumo", "cli.py", "__main__.py") else None
    if args is None:
        return ""
    return " ".join([argv_prefix] + [shlex.quote(a) for a in args])


def train_config(args: argparse.Namespace):
    """The :class:`~mtp_sumo.train.TrainConfig` of parsed ``train`` arguments (ValueError naming the option)."""
    from mtp_sumo.train import TrainConfig

    return TrainConfig(model=args.model, steps=args.steps, batch_size=args.batch_size, lr=args.lr,
                       lr_schedule=args.lr_schedule, lr_final=args.lr_final, clip=args.clip,
                       eval_every=args.eval_every, val_windows=args.val_windows, seed=args.seed,
                       threads=args.threads, hidden=args.hidden, recurrent=args.recurrent, latent=args.latent,
                       beta=args.beta, max_train_windows=args.max_train_windows,
                       data_repeats=tuple(args.data_repeat) if args.data_repeat else None, agents=args.agents,
                       init=args.init)


def cmd_train(args: argparse.Namespace) -> int:
    from mtp_sumo.data.windows import DataError
    from mtp_sumo.model import resolve_device
    from mtp_sumo.model.checkpoint import CheckpointError
    from mtp_sumo.train import train

    try:
        cfg = train_config(args)
        device = resolve_device(args.device)
        command = getattr(args, "command_line", None) or _command_line()
        summary = train(args.data, args.out, cfg, resume=args.resume, progress=not args.quiet, command=command,
                        log=(lambda _line: None) if args.quiet else None, device=device)
    except (DataError, CheckpointError, ValueError) as exc:
        return _error(exc)
    if args.quiet:
        return 0
    best = ", ".join(f"{k} {v:.4g}" for k, v in summary["best_val"].items())
    print(f"wrote {args.out} ({summary['steps_done']} steps on {summary['device']}, {summary['train_seconds']:.0f} s, "
          f"{summary['windows_per_s']} windows/s; best validation loss: {best})")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from mtp_sumo.data.windows import DataError
    from mtp_sumo.experiments.prediction import evaluate, markdown_table, write_outputs
    from mtp_sumo.model import resolve_device
    from mtp_sumo.model.checkpoint import CheckpointError

    import torch

    torch.set_num_threads(args.threads)
    try:
        device = resolve_device(args.device)
        report = evaluate(args.data, args.checkpoints, windows=args.windows, samples=args.samples, seed=args.seed,
                          known_ego_destination=not args.unknown_ego_destination, include_cv=not args.no_cv,
                          progress=not args.quiet, latent_temperature=args.latent_temperature,
                          backend=args.backend, device=device, agents=args.agents)
        out = Path(args.out) if args.out else Path("runs") / f"prediction-{Path(args.data).name}"
        written = write_outputs(report, out, args.json, figure=not args.no_figure)
    except (DataError, CheckpointError, ValueError) as exc:
        return _error(exc)
    if not args.quiet:
        print(markdown_table(report))
        print("wrote " + ", ".join(str(p) for p in written.values()))
    return 0


def add_parsers(subparsers) -> None:
    """Register ``train`` and ``evaluate-prediction`` on ``subparsers`` (from ``add_subparsers``)."""
    tr = subparsers.add_parser("train", help="train MTP or a baseline on a dataset store",
                               description="Train a model on DIR's training episodes (9:1 split by episode).")
    tr.add_argument("--data", required=True, nargs="+", metavar="DIR",
                    help="dataset folder (manifest.json + shards/); several: train on all of them (a family of "
                         "junctions), each split 9:1 by episode on its own; a flow dataset contributes its "
                         "scenes of the set's agent count (a focal car, its leader, the nearest others)")
    tr.add_argument("--agents", type=int, metavar="N",
                    help="agent count of the training set: that of the flow datasets' scenes; every grid dataset "
                         "must have it (default: the grid datasets' own, else 3)")
    tr.add_argument("--init", metavar="CHECKPOINT",
                    help="start from this checkpoint's weights (fine-tuning; its sizes and normalisation are kept, "
                         "--hidden ... --beta are unused); it must be of --model's kind and the data's agent count")
    tr.add_argument("--model", choices=MODEL_KINDS, default="mtp", help="model to train (default mtp)")
    tr.add_argument("--out", required=True, help="checkpoint to write (best weights); OUT.last.pt holds the resume state")
    tr.add_argument("--steps", type=int, default=3000, help="optimiser steps (default 3000)")
    tr.add_argument("--batch-size", type=int, default=200)
    tr.add_argument("--lr", type=float, default=1e-3)
    tr.add_argument("--lr-schedule", choices=["constant", "cosine"], default="constant")
    tr.add_argument("--lr-final", type=float, default=1e-4, help="final learning rate of the cosine schedule")
    tr.add_argument("--clip", type=float, default=1.0, help="gradient-norm clip")
    tr.add_argument("--eval-every", type=int, default=250, help="steps between validations")
    tr.add_argument("--val-windows", type=int, default=2000)
    tr.add_argument("--max-train-windows", type=int, default=None, help="train on a random subset of windows")
    tr.add_argument("--data-repeat", type=int, nargs="+", metavar="N",
                    help="with several --data folders: how many times each one's training windows enter an epoch, "
                         "one per folder (default 1 each), e.g. 2 1 1 to weight the first folder twice")
    tr.add_argument("--hidden", type=int, default=30)
    tr.add_argument("--recurrent", type=int, default=20)
    tr.add_argument("--latent", type=int, default=20)
    tr.add_argument("--beta", type=float, default=8.0)
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    tr.add_argument("--device", default="cpu", metavar="DEVICE",
                    help=f"where the model and batches live: {DEVICE_CHOICES} (auto: CUDA when torch sees a CUDA "
                         "device, else the CPU; default cpu, the bundled models' and the only one whose weights the "
                         "cards reproduce bit for bit); checkpoints are saved for the CPU either way")
    tr.add_argument("--resume", action="store_true", help="continue from OUT.last.pt if it exists")
    tr.add_argument("--quiet", action="store_true", help="print nothing but errors (no progress bar, no lines)")
    tr.set_defaults(func=cmd_train)

    ev = subparsers.add_parser("evaluate-prediction", help="minADE / minFDE of checkpoints (the paper's Table 1)",
                               description="Evaluate checkpoints on DIR's test windows as in the paper's Table 1.")
    ev.add_argument("--data", required=True, help="dataset folder: a grid dataset's test windows, or a flow "
                                                  "dataset's test scenes")
    ev.add_argument("--agents", type=int, metavar="N",
                    help="agent count of a flow dataset's scenes (default: the checkpoint files' count, 3 for "
                         "'bundled'); a grid dataset has its own, which this must match")
    ev.add_argument("--checkpoints", nargs="+", required=True,
                    help="checkpoint files, or 'bundled' for the bundled models of the data's agent count")
    ev.add_argument("--windows", type=int, default=1000, help="test windows (default 1000)")
    ev.add_argument("--samples", type=int, default=100, help="latent samples per window (default 100)")
    ev.add_argument("--latent-temperature", type=float, default=1.0, metavar="T",
                    help="draw the latent samples with their std times T (default 1, the paper's protocol; "
                         "MTPnav samples at 2.5)")
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--json", help="write the results as JSON here")
    ev.add_argument("--out", help="folder for table.md, table.csv, per_window.csv, example.png "
                                  "(default runs/prediction-<data name>)")
    ev.add_argument("--unknown-ego-destination", action="store_true",
                    help="do not filter modes by the ego's (agent 0's) known destination")
    ev.add_argument("--no-cv", action="store_true", help="leave out the constant-velocity baseline")
    ev.add_argument("--no-figure", action="store_true")
    ev.add_argument("--threads", type=int, default=1)
    ev.add_argument("--backend", choices=["fast", "torch"], default="fast",
                    help="MTP and MTP-fc through their compiled CPU path (fast, the default, as MTPnav runs them: "
                         "ego.mtpnav.backend) or eager PyTorch (torch); the other models always run in PyTorch")
    ev.add_argument("--device", default="cpu", metavar="DEVICE",
                    help=f"where the PyTorch models run: {DEVICE_CHOICES} (default cpu); the compiled path of "
                         "--backend fast is on the CPU whatever this says")
    ev.add_argument("--quiet", action="store_true", help="print nothing but errors (no progress bar, no table)")
    ev.set_defaults(func=cmd_evaluate)

