"""``mtp-sumo reproduce``: the bundled cards' recipes against what the cards recorded, the plan, and a real tiny
run (a test card under tests/data/reproduce: a family, two datasets, a model trained in two runs) that is
interrupted and resumed to the same weights as an uninterrupted run."""

from __future__ import annotations

import json
import os
import shlex
import signal
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

import pytest
import torch

from mtp_sumo import cli
from mtp_sumo.model.checkpoint import BUNDLED_DIR, read_payload
from mtp_sumo.model.cli import train_config
from mtp_sumo.reproduce import make_plan, parse_command, read_recipes

TINY_CARDS = Path(__file__).parent / "data" / "reproduce"
BUNDLED = sorted(p.stem for p in BUNDLED_DIR.glob("*.pt"))


def _option(argv, name):
    return argv[argv.index(name) + 1]


def _stages(commands) -> list[tuple[str, list[list[str]]]]:
    """The recipe's train commands grouped by the checkpoint they write, in the recipe's order."""
    stages: dict[str, list[list[str]]] = {}
    for argv in commands:
        if argv[0] == "train":
            stages.setdefault(_option(argv, "--out"), []).append(list(argv))
    return list(stages.items())


def _check_stage(name: str, record: dict, out: str, trains: list[list[str]]) -> list[dict]:
    """One checkpoint's train commands against the training record that made it (a card, or its ``init``);
    returns the record's dataset blocks."""
    # the recorded command, but into the recipe's --out and without --quiet; every run but the first resumes
    recorded = shlex.split(record["command"])[1:]
    recorded[recorded.index("--out") + 1] = out
    recorded = [a for a in recorded if a not in ("--quiet", "--resume")]
    for k, argv in enumerate(trains):
        assert ("--resume" in argv) == (k > 0), (name, out, k)
        bare = [a for a in argv if a != "--resume"]
        bare[bare.index("--steps") + 1] = _option(recorded, "--steps")
        assert bare == recorded, (name, out)
    steps = [int(_option(argv, "--steps")) for argv in trains]
    assert steps == sorted(set(steps)) and steps[-1] == record["train"]["steps_done"]
    last = train_config(parse_command(trains[-1], name))
    assert {k: v for k, v in json.loads(json.dumps(asdict(last))).items() if v is not None} == \
           {k: v for k, v in record["train"]["config"].items() if v is not None}, (name, out)
    # the learning rate of every validation step is the one the runs give it (a warm restart per run)
    for entry in record["validation_history"]:
        run = next(s for s in steps if s >= entry["step"])
        cfg = train_config(parse_command(trains[steps.index(run)], name))
        assert cfg.lr_at(entry["step"] - 1) == pytest.approx(entry["lr"], rel=1e-9), (name, entry["step"])
    datasets = record.get("datasets", [record["dataset"]])
    assert _option(trains[-1], "--data") == datasets[0]["path"]
    return datasets


def test_every_bundled_checkpoint_has_a_recipe_that_matches_its_card():
    recipes = read_recipes(BUNDLED_DIR)
    assert sorted(recipes) == BUNDLED and len(BUNDLED) == 12
    for name, commands in recipes.items():
        card = json.loads((BUNDLED_DIR / f"{name}.json").read_text())
        # the last checkpoint written is the card's; each earlier one is the --init of the next (a fine-tune),
        # whose training record the card holds under "init"
        stages = _stages(commands)
        assert stages[-1][0] == f"models/{card['checkpoint']}"
        records, record = [], card
        for out, trains in reversed(stages):
            assert record is not None, (name, f"the card has no init record for {out}")
            records.append((out, trains, record))
            init = record.get("init")
            if init is not None:
                assert all(_option(argv, "--init") == f"{Path(out).parent}/{init['checkpoint']}"
                           for argv in trains), name
            record = init
        assert record is None, (name, "the card's init record has no train commands in the recipe")
        datasets: dict[str, dict] = {}
        for out, trains, record in records:
            for d in _check_stage(name, record, out, trains):
                datasets.setdefault(d["path"], d)
        # every dataset trained on is generated with its recorded --limit, from the config recorded
        generated = {_option(c, "--out"): c for c in commands if c[0] == "generate"}
        assert sorted(generated) == sorted(datasets)
        for d in datasets.values():
            argv = generated[d["path"]]
            assert int(_option(argv, "--limit")) == d["limit"]
            source = argv[1]
            if d["config"]["network"]["net_file"] is None:  # the bundled cross: a shipped config
                assert source == f"datasets/{d['config']['name']}"
            else:  # a family member's YAML, written by an earlier network family command of the recipe
                folder = source.split("/datasets/")[0]
                assert source == f"{folder}/datasets/{d['config']['name']}.yaml"
                assert d["config"]["network"]["net_file"].endswith(f"/{folder}/nets/junction_{source[-7:-5]}.net.xml")
                family = [c for c in commands if c[:3] == ("network", "family", folder)]
                assert len(family) == 1 and commands.index(family[0]) < commands.index(argv)


def test_the_recipes_family_commands_rebuild_the_cards_dataset_configs(tmp_path, run_cli):
    """The three-agent sets: the recipe's network family commands write YAMLs whose configs hash as the card's
    (with the card's net file path, which the hash includes); the datasets on them are the card's only if
    the nets are too (checked by generating them: the same episode counts)."""
    from mtp_sumo.data.config import load_dataset_config

    card = json.loads((BUNDLED_DIR / "mtp-3agents.json").read_text())
    commands = read_recipes(BUNDLED_DIR)["mtp-3agents"]
    for argv in commands:
        if argv[0] == "network":
            assert run_cli(*argv, cwd=tmp_path).returncode == 0
    by_out = {_option(c, "--out"): c for c in commands if c[0] == "generate"}
    for d in card["datasets"]:
        config = load_dataset_config(by_out[d["path"]][1] if d["config"]["network"]["net_file"] is None
                                     else tmp_path / by_out[d["path"]][1])
        if config.network.net_file is not None:
            config = config.model_copy(update={"network": config.network.model_copy(
                update={"net_file": Path(d["config"]["network"]["net_file"])})})
        assert config.config_hash == d["config_hash"], d["path"]


def test_dry_run_lists_every_bundled_checkpoints_commands_once(tmp_path, capsys):
    out = tmp_path / "repro"
    assert cli.main(["reproduce", "--dry-run", "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith(f"64 commands for 12 checkpoints (mtp-2agents, mtp-fc-2agents, gru-2agents, "
                               f"mfp-2agents, mtp-3agents,") and lines[0].endswith(f"each run in {out}:")
    listed = [line.split("] ", 1)[1] for line in lines[1:]]
    assert len(listed) == len(set(listed)) == 64
    for name, commands in read_recipes(BUNDLED_DIR).items():
        positions = [listed.index("mtp-sumo " + shlex.join(argv)) for argv in commands]
        assert positions == sorted(positions), name  # in the recipe's order
    assert sum(line.startswith("mtp-sumo generate datasets/three_agent ") for line in listed) == 1  # shared
    assert sum(line.startswith("mtp-sumo generate datasets/flows_cross ") for line in listed) == 1
    assert not out.exists()  # a dry run writes nothing
    assert cli.main(["reproduce", "--dry-run", "--only", "mtp-3agents,gru-3agents", "--out", str(out)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert lines[0].startswith("19 commands for 2 checkpoints (mtp-3agents, gru-3agents)")
    assert not any("two_agent" in line or "four_agent" in line for line in lines)
    assert sum("train " in line for line in lines) == 3  # the family model, its fine-tune, the GRU


@pytest.mark.parametrize("argv, words", [
    (["--only", "mtp-5agents"], "--only: no card 'mtp-5agents' in"),
    (["--only", ","], "--only: name at least one card"),
    (["--workers", "0"], "--workers: must be at least 1, got 0"),
    (["--out", str(BUNDLED_DIR / "again")], "is inside the package"),
])
def test_reproduce_errors_are_one_line(argv, words, capsys):
    assert cli.main(["reproduce", "--dry-run", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mtp-sumo: error: ") and words in err[0], err


def test_a_card_without_a_usable_recipe_is_one_line(tmp_path, capsys):
    cards = tmp_path / "cards"
    cards.mkdir()
    tiny = json.loads((TINY_CARDS / "tiny-2agents.json").read_text())
    for recipe, words in (({}, "no recipe"),
                          ({"commands": [["run", "three_agent_hard"]]}, "a recipe runs only network family, "),
                          ({"commands": [["train", "--data", "/abs/data", "--out", "models/tiny-2agents.pt"]]},
                           "/abs/data is not inside the output folder"),
                          ({"commands": [["train", "--data", "d", "--init", "/abs/m.pt", "--out", "models/tiny-2agents.pt"]]},
                           "/abs/m.pt is not inside the output folder"),
                          ({"commands": [["train", "--data", "d", "--out", "m.pt", "--stepz", "3"]]},
                           "unrecognized arguments: --stepz 3"),
                          ({"commands": [["generate", "datasets/two_agent", "--out", "d"]]},
                           "the recipe's last command must be the train command that writes tiny-2agents.pt")):
        (cards / "tiny-2agents.json").write_text(json.dumps({**tiny, "recipe": recipe}))
        assert cli.main(["reproduce", "--dry-run", "--cards", str(cards)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0], (words, err)


def _weights(path: Path) -> dict:
    return torch.load(path, weights_only=True)["state"]


def _val(card_path: Path) -> list[dict]:
    history = json.loads(card_path.read_text())["validation_history"]
    return [{k: v for k, v in h.items() if k == "step" or k.startswith("val_")} for h in history]


@pytest.mark.slow
def test_a_tiny_recipe_generates_trains_and_resumes_to_the_same_weights(tmp_path, run_cli):
    cards = ["reproduce", "--cards", str(TINY_CARDS), "--workers", "1"]
    ckpt = Path("models/tiny-2agents.pt")
    # uninterrupted
    a = tmp_path / "a"
    done = run_cli(*cards, "--out", a, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    text = done.stdout
    for k, verb in enumerate(["network family", "generate", "generate", "train", "train (resume at step 12)"], 1):
        assert f"[{k}/5] {verb}: mtp-sumo " in text, verb
        assert f"[{k}/5] {verb.split(' (')[0]} finished in " in text
    assert "all 5 steps finished in" in text and f"tiny-2agents: {a / ckpt}; best validation loss trajectory" in text
    first = read_payload(a / "models/tiny-2agents.pt.last.pt")
    assert first["resume"]["step"] == 18 and json.loads((a / ckpt).with_suffix(".json").read_text())[
        "train"]["steps_done"] == 18
    for name in ("data/two_agent", "data/family_ds/j00"):
        assert json.loads((a / name / "manifest.json").read_text())["episodes"] > 20

    # interrupted during training (Ctrl-C reaches the whole group, as from a terminal), then run again
    b = tmp_path / "b"
    proc = subprocess.Popen([sys.executable, "-m", "mtp_sumo.cli", *cards, "--out", str(b)], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    last = b / "models/tiny-2agents.pt.last.pt"
    try:
        deadline = time.monotonic() + 300
        while not last.is_file() and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.02)
        os.killpg(proc.pid, signal.SIGINT)
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, (out[-2000:], err[-3000:])
    assert err.strip().splitlines()[-1] == "mtp-sumo: interrupted; rerun the same command to resume"
    stopped = read_payload(last)["resume"]["step"]
    assert 3 <= stopped < 18
    plan = run_cli("reproduce", "--cards", TINY_CARDS, "--out", b, "--dry-run")
    assert plan.returncode == 0  # stopped in the first run: both resume; in the second: the first is done
    assert plan.stdout.count(f"  # resume at step {stopped}") == (2 if stopped < 12 else 1)
    assert plan.stdout.count("  # done") == (0 if stopped < 12 else 1)
    again = run_cli(*cards, "--out", b, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert f"(resume at step {stopped}): mtp-sumo train " in again.stdout
    assert f"resumed models/tiny-2agents.pt.last.pt at step {stopped}" in again.stdout + again.stderr
    # the same datasets, the same weights and validation losses as the uninterrupted run
    for name in ("data/two_agent", "data/family_ds/j00"):
        shards = [json.loads((run / name / "manifest.json").read_text())["shards"] for run in (a, b)]
        keys = ("episodes", "pruned", "failed", "rows")  # a family member's config hash holds its net's path
        assert [[e[k] for k in keys] for e in shards[0]] == [[e[k] for k in keys] for e in shards[1]], name
        if name == "data/two_agent":  # the bundled cross's holds none: the same bytes
            assert [e["sha256"] for e in shards[0]] == [e["sha256"] for e in shards[1]]
    wa, wb = _weights(a / ckpt), _weights(b / ckpt)
    assert wa.keys() == wb.keys()
    for module in wa:
        for key in wa[module]:
            assert torch.equal(wa[module][key], wb[module][key]), (module, key)
    assert _val((a / ckpt).with_suffix(".json")) == _val((b / ckpt).with_suffix(".json"))
    # finished: a third run trains nothing
    third = run_cli(*cards, "--out", b, timeout=600)
    assert third.returncode == 0 and third.stdout.count("done already (models/tiny-2agents.pt.last.pt") == 2
    assert torch.equal(_weights(b / ckpt)["trajectory"][next(iter(wa["trajectory"]))],
                       wa["trajectory"][next(iter(wa["trajectory"]))])


def test_make_plan_orders_cards_and_shares_commands():
    plan = make_plan(BUNDLED_DIR, Path("out"), ["mfp-2agents", "mtp-2agents"])
    assert plan.models == ("mtp-2agents", "mfp-2agents")  # MTP first, whatever the order asked
    shared = [s for s in plan.steps if s.verb != "train"]
    mtp_only = [s for s in shared if s.models == ("mtp-2agents",)]
    assert [s.argv[1] for s in mtp_only] == ["datasets/flows_cross"]  # the traffic set MTP is fine-tuned on
    assert all(s.models == ("mtp-2agents", "mfp-2agents") for s in shared if s not in mtp_only)
    assert plan.checkpoint("mfp-2agents") == Path("out/models/mfp-2agents.pt")
