"""`mtp-sumo benchmark`: paired runs, a Table-2-shaped summary, in worker processes."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

from mtp_sumo.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_benchmark_writes_paired_summary(tmp_path, capsys):
    """Two scenarios x two controllers in two worker processes: summary.csv, table.md, figure, paired seeds."""
    out = tmp_path / "bench"
    rc = main(["benchmark", str(ROOT / "scenarios/two_agent_hard.yaml"), str(ROOT / "scenarios/three_agent_easy.yaml"),
               "--trials", "4", "--controllers", "autopilot,mpc", "--workers", "2", "--seed", "9", "--out", str(out)])
    assert rc == 0
    summary = pd.read_csv(out / "summary.csv")
    for col in ["scenario", "controller", "trials", "collision_rate", "time_mean_s", "time_std_s",
                "planning_p50_ms", "planning_p95_ms"]:
        assert col in summary.columns
    assert list(summary["controller"]) == ["autopilot", "mpc", "autopilot", "mpc"]
    for row in summary.itertuples():  # the paper's C: ego collisions plus trials that did not arrive in time
        r = pd.read_csv(out / row.scenario / row.controller / "results.csv")
        assert row.collision_rate == r["collided"].mean()
        assert row.timeout_rate == ((r["collided"] == 0) & (r["arrived"] == 0)).mean()
        assert abs(row.failure_rate - (1 - r["arrived"].mean())) < 1e-12
    assert (summary["trials"] == 4).all()
    assert summary.loc[summary.controller == "autopilot", "planning_p50_ms"].isna().all()
    assert (summary.loc[summary.controller == "mpc", "planning_p50_ms"] > 0).all()
    a = pd.read_csv(out / "two_agent_hard/autopilot/results.csv")
    b = pd.read_csv(out / "two_agent_hard/mpc/results.csv")
    assert list(a["seed"]) == list(b["seed"])  # paired trials
    table = (out / "table.md").read_text()
    assert "| autopilot | T (s) |" in table and "C (%)" in table
    # the planning latency of the controller that plans, after its C row; none for the autopilot
    lines = table.splitlines()
    planning = [k for k, line in enumerate(lines) if line.startswith("| | planning p50 / p95 (ms) |")]
    assert len(planning) == 1, table
    mpc = summary[summary.controller == "mpc"]
    assert lines[planning[0]] == "| | planning p50 / p95 (ms) | " + " | ".join(
        f"{r.planning_p50_ms:.1f} / {r.planning_p95_ms:.1f}" for r in mpc.itertuples()) + " |"
    assert lines[planning[0] - 2].startswith("| mpc | T (s) |")
    assert (out / "summary.png").stat().st_size > 10_000
    console = capsys.readouterr().out
    assert "two_agent_hard" in console and table in console
    wrote = console.splitlines()[-1]  # every file beside the runs' folders
    assert wrote.startswith(f"wrote {out / 'summary.csv'}, ") and wrote.endswith(" s"), wrote
    names = wrote.removeprefix("wrote ").rsplit(" in ", 1)[0].split(", ")
    assert sorted(Path(n).name for n in names) == sorted(p.name for p in out.iterdir() if p.is_file())


@pytest.mark.slow
def test_benchmark_on_a_local_ray_instance_matches_local(tmp_path):
    """--executor ray (a local Ray instance) gives byte-identical results to the local process pool."""
    args = [str(ROOT / "scenarios/two_agent_easy.yaml"), "--trials", "3", "--controllers", "autopilot,mpc",
            "--workers", "2", "--seed", "4", "--quiet"]
    assert main(["benchmark", *args, "--out", str(tmp_path / "local")]) == 0
    assert main(["benchmark", *args, "--executor", "ray", "--out", str(tmp_path / "ray")]) == 0
    for c in ("autopilot", "mpc"):
        local = (tmp_path / "local/two_agent_easy" / c / "results.csv").read_bytes()
        assert local == (tmp_path / "ray/two_agent_easy" / c / "results.csv").read_bytes()


def test_table_counts_trials_that_ended_in_a_sumo_error(tmp_path):
    """table.md says how many trials of a cell ended in a SUMO error (they are left out of C and T)."""
    from mtp_sumo.experiments.navigation import markdown_table, summarise

    for controller, errors in (("autopilot", ["", "", "SumoError: boom"]), ("mpc", ["", "", ""])):
        d = tmp_path / "s" / controller
        d.mkdir(parents=True)
        pd.DataFrame({"trial": [0, 1, 2], "seed": [1, 2, 3], "controller": controller, "collided": [1, 0, 0],
                      "collided_sumo": 0, "collided_geometric": 0, "arrived": [0, 1, 0],
                      "time_to_destination_s": [30.0, 12.0, 30.0], "min_distance_m": 3.0, "takeover_time_s": 1.0,
                      "handback_time_s": 5.0, "background_collisions": 0, "error": errors}).to_csv(
            d / "results.csv", index=False)
        pd.DataFrame({"trial": [0, 1, 2], "controller": controller, "planning_calls": 0, "planning_p50_ms": float("nan"),
                      "planning_p95_ms": float("nan"), "planning_max_ms": float("nan")}).to_csv(
            d / "timing.csv", index=False)
    summary = summarise({("s", "autopilot"): tmp_path / "s/autopilot", ("s", "mpc"): tmp_path / "s/mpc"}, "mpc")
    row = summary[summary.controller == "autopilot"].iloc[0]
    assert row.errors == 1 and row.trials == 2 and row.collision_rate == 0.5
    table = markdown_table(summary, "mpc")
    assert "50 ± 35 (1 SUMO error)" in table
    assert "left out of C and T" in table


def test_resume_keeps_the_finished_runs_and_runs_the_rest(tmp_path, capsys):
    """An interrupted benchmark (one run's record missing, as if it died writing its files) rerun with
    --resume: the finished run is kept untouched, the other is run again, and the summary is the same."""
    out = tmp_path / "bench"
    args = ["benchmark", str(ROOT / "scenarios/two_agent_hard.yaml"), "--trials", "3", "--controllers",
            "autopilot,mpc", "--seed", "6", "--out", str(out)]
    assert main(args) == 0
    first = (out / "summary.csv").read_text().splitlines()
    kept, redo = out / "two_agent_hard/autopilot", out / "two_agent_hard/mpc"
    kept_stamp = (kept / "results.csv").stat().st_mtime_ns
    (redo / "run.json").unlink()
    (redo / "results.csv").write_text("trial\n")  # a half-written run: not to be kept
    capsys.readouterr()
    assert main([*args, "--resume"]) == 0
    assert "kept 1 finished runs" in capsys.readouterr().out
    assert (kept / "results.csv").stat().st_mtime_ns == kept_stamp
    assert len(pd.read_csv(redo / "results.csv")) == 3
    cols = lambda lines: [",".join(line.split(",")[:11]) for line in lines]  # noqa: E731 (planning times vary)
    assert cols((out / "summary.csv").read_text().splitlines()) == cols(first)
    # another trial count or seed is another run: nothing is kept
    assert main([*args[:-4], "--seed", "7", "--out", str(out), "--resume"]) == 0
    assert "kept 0 finished runs" in capsys.readouterr().out


def test_ctrl_c_says_how_to_resume(tmp_path, capsys, monkeypatch):
    """Ctrl-C during a benchmark: exit status 130 and one line naming --resume."""
    import mtp_sumo.experiments.navigation as navigation

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(navigation, "run_benchmark", interrupted)
    assert main(["benchmark", str(ROOT / "scenarios/two_agent_hard.yaml"), "--out", str(tmp_path), "--quiet"]) == 130
    assert capsys.readouterr().err.splitlines() == [
        "mtp-sumo: interrupted; rerun it with --resume to keep the runs it finished"]


@pytest.mark.slow
def test_ctrl_c_stops_a_benchmark_at_once_and_resume_keeps_what_finished(tmp_path):
    """Ctrl-C to the whole process group of a two-worker benchmark: it exits at once with 130 and one
    line (no waiting for the runs in flight, no warnings from the stopped workers), and --resume then
    keeps the runs that had finished."""
    out = tmp_path / "bench"
    cmd = [sys.executable, "-m", "mtp_sumo.cli", "benchmark", str(ROOT / "scenarios/two_agent_hard.yaml"),
           str(ROOT / "scenarios/three_agent_hard.yaml"), "--trials", "4", "--controllers", "autopilot,mpc",
           "--workers", "2", "--seed", "4", "--out", str(out), "--quiet"]
    # as in tests/test_generate.py: a terminal's default for SIGINT, whoever started pytest
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 180
        while not list(out.glob("*/*/run.json")):
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, "no run finished"
            time.sleep(0.05)
        os.killpg(proc.pid, signal.SIGINT)
        t0 = time.monotonic()
        _, stderr = proc.communicate(timeout=60)
        stopped_s = time.monotonic() - t0
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert proc.returncode == 130, stderr
    assert stderr.splitlines() == ["mtp-sumo: interrupted; rerun it with --resume to keep the runs it finished"]
    assert stopped_s < 30  # about 0.5 s here; before, it waited for every run in flight to finish
    finished = sorted(p.parent for p in out.glob("*/*/run.json"))
    assert 1 <= len(finished) < 4
    stamps = {d: (d / "results.csv").stat().st_mtime_ns for d in finished}
    done = subprocess.run([*cmd[:-1], "--resume"], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    assert f"kept {len(finished)} finished runs" in done.stdout
    assert {d: (d / "results.csv").stat().st_mtime_ns for d in finished} == stamps
    assert len(list(out.glob("*/*/run.json"))) == 4
