"""``mtp-sumo reproduce``: rebuild the bundled checkpoints from the recipes on their cards.

Every bundled model's card (``mtp_sumo/models/NAME.json``) has a ``recipe``: the ``mtp-sumo`` commands that
made the checkpoint, in order, each an argument list whose paths are relative to one output folder::

    "recipe": {"commands": [
        ["network", "family", "data/family", "--count", "7", "--seed", "0", "--dataset", "datasets/three_agent"],
        ["generate", "datasets/three_agent", "--out", "data/three_agent", "--limit", "115000"],
        ["generate", "data/family/datasets/three_agent_junction_00.yaml", "--out", "data/family_ds/j00", ...],
        ["train", "--data", "data/three_agent", "data/family_ds/j00", ..., "--out", "models/mtp-3agents.pt",
         "--steps", "1500", "--lr-schedule", "cosine", "--lr-final", "5e-5"]]}

A model trained in several runs has one ``train`` command per run, each later one with a larger ``--steps``
and ``--resume`` (the cosine is recomputed over the new total: a warm restart). Dataset configs are shipped
names (``datasets/three_agent``) or files that an earlier command wrote into the output folder.

The plan (:func:`make_plan`) is the commands of every card asked for, each once, in their order (models
that share a dataset share its commands), cards ordered by agent count, then MTP, MTP-fc, GRU, MFP. Each
command runs as ``python -m mtp_sumo ARGS`` in the output folder, with this package first on the path.

Stopped and started again, it goes on where it stopped: ``network family`` is rebuilt (seconds, the same
files), ``generate`` resumes by itself (finished shards are kept and checked), and a ``train`` command is
skipped once its ``OUT.last.pt`` has reached the command's ``--steps``, or given ``--resume`` if it stopped
before (batches are a function of the step and every random state is saved, so the weights are those of an
uninterrupted run: ``tests/test_reproduce.py``).
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import os
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

from mtp_sumo.errors import UsageError, UserError
from mtp_sumo.model.kinds import MODEL_KINDS

#: the verbs a recipe may use (the first words of each command)
RECIPE_VERBS = (("network", "family"), ("generate",), ("train",))
#: where ``reproduce`` writes when no ``--out`` is given (relative to the working folder)
DEFAULT_OUT = Path("out/reproduce")


@dataclass(frozen=True)
class Step:
    """One command of the plan: ``argv`` (the ``mtp-sumo`` arguments, paths relative to the output folder)
    and the cards that need it."""

    argv: tuple[str, ...]
    models: tuple[str, ...]

    @property
    def verb(self) -> str:
        return "network family" if self.argv[:2] == ("network", "family") else self.argv[0]

    def line(self, argv: tuple[str, ...] | None = None) -> str:
        return "mtp-sumo " + shlex.join(argv or self.argv)


@dataclass(frozen=True)
class Plan:
    """The steps that rebuild ``models`` (card names) into ``out``; ``cards`` is the folder they came from."""

    cards: Path
    out: Path
    models: tuple[str, ...]
    steps: tuple[Step, ...]

    def checkpoint(self, model: str) -> Path:
        """Where the plan writes ``model``'s checkpoint (its last train command's ``--out``)."""
        train = [s for s in self.steps if s.verb == "train" and model in s.models][-1]
        return self.out / parse_command(train.argv, f"{model}.json").out


def recipe_parser() -> argparse.ArgumentParser:
    """An ``mtp-sumo`` parser of the verbs a recipe may use, registered by those verbs' own modules."""
    from mtp_sumo.data import cli as data_cli
    from mtp_sumo.model import cli as model_cli
    from mtp_sumo.network import cli as network_cli

    parser = argparse.ArgumentParser(prog="mtp-sumo")
    sub = parser.add_subparsers(dest="command", required=True)
    for verbs in (network_cli, data_cli, model_cli):
        verbs.add_parsers(sub)
    return parser


def parse_command(argv: tuple[str, ...] | list[str], where: str) -> argparse.Namespace:
    """``argv`` parsed as ``mtp-sumo`` parses it (:func:`recipe_parser`); a bad command is one
    :class:`UsageError` line."""
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured), contextlib.redirect_stdout(captured):
            return recipe_parser().parse_args(list(argv))
    except SystemExit:
        lines = captured.getvalue().strip().splitlines()
        problem = lines[-1].split("error: ", 1)[-1] if lines else "not an mtp-sumo command"
        raise UsageError(f"{where}: recipe command `mtp-sumo {shlex.join(argv)}`: {problem}") from None


def _card_order(card: dict) -> tuple:
    kind = card.get("model")
    return (card.get("n_agents", 0), MODEL_KINDS.index(kind) if kind in MODEL_KINDS else len(MODEL_KINDS))


def read_recipes(cards_dir: Path | str) -> dict[str, tuple[tuple[str, ...], ...]]:
    """Every card in ``cards_dir`` (``NAME.json`` beside ``NAME.pt``, or any JSON with a ``checkpoint`` key)
    -> its recipe's commands, checked: known verbs, commands the parser takes, relative paths, and a last
    ``train`` command that writes the card's checkpoint. Ordered by agent count, then model kind."""
    cards_dir = Path(cards_dir)
    if not cards_dir.is_dir():
        raise UsageError(f"--cards: {cards_dir} is not a folder")
    cards = {}
    for path in sorted(cards_dir.glob("*.json")):
        try:
            card = json.loads(path.read_text())
        except ValueError:
            raise UsageError(f"{path}: not JSON") from None
        if isinstance(card, dict) and "checkpoint" in card:
            cards[path.stem] = card
    if not cards:
        raise UsageError(f"{cards_dir}: no model cards (NAME.json with a 'checkpoint' key)")
    recipes = {}
    for name, card in sorted(cards.items(), key=lambda item: (_card_order(item[1]), item[0])):
        where = f"{cards_dir / name}.json"
        commands = (card.get("recipe") or {}).get("commands") if isinstance(card.get("recipe"), dict) else None
        if not commands or not all(isinstance(c, list) and c and all(isinstance(a, str) for a in c)
                                   for c in commands):
            raise UsageError(f"{where}: no recipe (a 'recipe': {{'commands': [[ARG, ...], ...]}} field listing the "
                             "mtp-sumo commands that made the checkpoint)")
        for argv in commands:
            if not any(tuple(argv[:len(verb)]) == verb for verb in RECIPE_VERBS):
                raise UsageError(f"{where}: recipe command `mtp-sumo {shlex.join(argv)}`: a recipe runs only "
                                 + ", ".join(" ".join(v) for v in RECIPE_VERBS))
            args = parse_command(argv, where)
            paths = [getattr(args, key) for key in ("out", "dataset", "init") if isinstance(getattr(args, key, None), str)]
            paths += list(getattr(args, "data", None) or [])
            absolute = [p for p in paths if Path(p).is_absolute() or ".." in Path(p).parts]
            if absolute:
                raise UsageError(f"{where}: recipe command `mtp-sumo {shlex.join(argv)}`: {absolute[0]} is not "
                                 "inside the output folder (paths are relative to it)")
        last = commands[-1]
        if last[0] != "train" or Path(parse_command(last, where).out).name != card["checkpoint"]:
            raise UsageError(f"{where}: the recipe's last command must be the train command that writes "
                             f"{card['checkpoint']}")
        recipes[name] = tuple(tuple(c) for c in commands)
    return recipes


def make_plan(cards_dir: Path | str, out: Path | str, only: list[str] | None = None) -> Plan:
    """The steps that rebuild the cards' checkpoints (all, or the names in ``only``) into ``out``."""
    cards_dir, out = Path(cards_dir), Path(out)
    check_out(out)
    recipes = read_recipes(cards_dir)
    if only:
        unknown = [name for name in only if name not in recipes]
        if unknown:
            raise UsageError(f"--only: no card {unknown[0]!r} in {cards_dir} (there are: {', '.join(recipes)})")
        recipes = {name: commands for name, commands in recipes.items() if name in only}
    needed: dict[tuple[str, ...], list[str]] = {}
    for name, commands in recipes.items():
        for argv in commands:
            needed.setdefault(argv, [])
            if name not in needed[argv]:
                needed[argv].append(name)
    return Plan(cards_dir, out, tuple(recipes), tuple(Step(argv, tuple(models)) for argv, models in needed.items()))


def check_out(out: Path) -> None:
    """The output folder must not lie inside the installed package."""
    package = Path(__file__).resolve().parent
    resolved = out.resolve()
    if resolved == package or package in resolved.parents:
        raise UsageError(f"--out: {out} is inside the package ({package}); choose a folder of your own")


def train_progress(step: Step, out: Path) -> tuple[int | None, int]:
    """A train step's state in ``out``: (the step its ``OUT.last.pt`` reached, or None without one; the
    command's ``--steps``). A resume file of a run with other options is a :class:`UsageError`."""
    from mtp_sumo.model.checkpoint import read_payload
    from mtp_sumo.model.cli import train_config
    from mtp_sumo.train import last_path

    args = parse_command(step.argv, step.line())
    last = last_path(out / args.out)
    if not last.is_file():
        return None, args.steps
    resume = read_payload(last).get("resume") or {}
    saved, wanted = dict(resume.get("train_config") or {}), asdict(train_config(args))
    changed = sorted(k for k in saved.keys() | wanted.keys() if k != "steps" and saved.get(k) != wanted.get(k))
    if changed:
        raise UsageError(f"{last}: holds a run with other options ({', '.join(changed)}) than `{step.line()}`; "
                         "delete it or reproduce into another --out")
    return int(resume.get("step", 0)), args.steps


def step_state(step: Step, out: Path) -> str:
    """What running ``step`` in ``out`` would do: ``"run"``, ``"resume at step N"`` or ``"done"``."""
    if step.verb != "train":
        return "run"  # network family rebuilds the same files; generate resumes by itself
    reached, steps = train_progress(step, out)
    if reached is None:
        return "run"
    return "done" if reached >= steps else f"resume at step {reached}"


def _child_env() -> dict[str, str]:
    """This environment, with the folder this package was imported from first on ``PYTHONPATH`` unless it is
    a site-packages folder (an installed package is found there anyway): the commands run this code, from
    a checkout too, whatever folder they run in."""
    import site

    root = os.path.realpath(Path(__file__).resolve().parent.parent)
    env = dict(os.environ)
    installed = {os.path.realpath(p) for p in [*site.getsitepackages(), site.getusersitepackages()]}
    if root not in installed:
        env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def _run_child(argv: list[str], cwd: Path) -> int:
    """``python -m mtp_sumo ARGV`` in ``cwd``; its exit status. Ctrl-C reaches it with this process (one
    foreground group); if it reached this process alone, it is passed on; either way the command is given
    time to stop cleanly before KeyboardInterrupt goes on up."""
    proc = subprocess.Popen([sys.executable, "-m", "mtp_sumo", *argv], cwd=cwd, env=_child_env())
    try:
        return proc.wait()
    except KeyboardInterrupt:
        try:
            proc.wait(timeout=2)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        raise


def run_plan(plan: Plan, workers: int | None = None, echo: Callable[[str], None] = print) -> list[Path]:
    """Run every step not done yet (:func:`step_state`), a line before and after each; returns the
    checkpoints written. A command that fails stops the run (:class:`UserError`; its own error is above);
    one stopped by Ctrl-C raises KeyboardInterrupt. Rerunning goes on from there."""
    plan.out.mkdir(parents=True, exist_ok=True)
    n = len(plan.steps)
    t_all = time.perf_counter()
    for k, step in enumerate(plan.steps, 1):
        state = step_state(step, plan.out)
        if state == "done":
            echo(f"[{k}/{n}] done already ({parse_command(step.argv, '').out}.last.pt reached its --steps): "
                 f"{step.line()}")
            continue
        argv = list(step.argv)
        if state.startswith("resume") and "--resume" not in argv:
            argv.append("--resume")
        if step.verb == "generate" and workers is not None and "--workers" not in argv:
            argv += ["--workers", str(workers)]
        echo(f"[{k}/{n}] {step.verb}" + (f" ({state})" if state != "run" else "") + f": {step.line(tuple(argv))}")
        t0 = time.perf_counter()
        code = _run_child(argv, plan.out)
        if code == 130:
            raise KeyboardInterrupt
        if code != 0:
            raise UserError(f"step {k} of {n} failed (exit status {code}; its output is above): {step.line(tuple(argv))}; "
                            "rerun mtp-sumo reproduce to go on from there")
        echo(f"[{k}/{n}] {step.verb} finished in {_duration(time.perf_counter() - t0)}")
    echo(f"all {n} steps finished in {_duration(time.perf_counter() - t_all)}")
    return [plan.checkpoint(model) for model in plan.models]


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.0f} min"
    return f"{seconds / 3600:.1f} h"


def compare_lines(plan: Plan) -> list[str]:
    """Per model: its reproduced checkpoint and best validation losses beside the card's."""
    from mtp_sumo.train import card_path

    lines = []
    for model in plan.models:
        ckpt = plan.checkpoint(model)
        made = json.loads(card_path(ckpt).read_text())["train"]["best_val"] if card_path(ckpt).is_file() else {}
        card = json.loads((plan.cards / f"{model}.json").read_text()).get("train", {}).get("best_val", {})
        losses = ", ".join(f"{key} {value:.4g}" + (f" (card {card[key]:.4g})" if key in card else "")
                           for key, value in made.items())
        lines.append(f"{model}: {ckpt}" + (f"; best validation loss {losses}" if losses else ""))
    return lines


def dry_run_lines(plan: Plan) -> list[str]:
    """The plan as it would run: a header, then each command with what it would do in ``plan.out``."""
    what = "checkpoint" if len(plan.models) == 1 else "checkpoints"
    lines = [f"{len(plan.steps)} commands for {len(plan.models)} {what} ({', '.join(plan.models)}), "
             f"each run in {plan.out}:"]
    for k, step in enumerate(plan.steps, 1):
        state = step_state(step, plan.out)
        lines.append(f"[{k}/{len(plan.steps)}] {step.line()}" + (f"  # {state}" if state != "run" else ""))
    return lines
