"""`mtp-sumo benchmark`: paired runs, a Table-2-shaped summary, in worker processes."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from mtp_sumo.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_benchmark_writes_paired_summary(tmp_path, capsys):
    """Two scenarios x two controllers in two worker processes: summary.csv, table.md, figure, paired seeds."""
    out = tmp_path / "bench"
    rc = main(["benchmark", str(ROOT / "scenarios/two_agent_hard.yaml"), str(ROOT / "scenarios/three_agent_easy.yaml"),
               "--trials", "4", "--controllers", "autopilot,mpc", "--workers", "2", "--seed", "9", "--out", str(out),
               "--quiet"])
    assert rc == 0
    summary = pd.read_csv(out / "summary.csv")
    for col in ["scenario", "controller", "trials", "collision_rate", "time_mean_s", "time_std_s",
                "planning_p50_ms", "planning_p95_ms"]:
        assert col in summary.columns
    assert list(summary["controller"]) == ["autopilot", "mpc", "autopilot", "mpc"]
    assert (summary["trials"] == 4).all()
    assert summary.loc[summary.controller == "autopilot", "planning_p50_ms"].isna().all()
    assert (summary.loc[summary.controller == "mpc", "planning_p50_ms"] > 0).all()
    a = pd.read_csv(out / "two_agent_hard/autopilot/results.csv")
    b = pd.read_csv(out / "two_agent_hard/mpc/results.csv")
    assert list(a["seed"]) == list(b["seed"])  # paired trials
    table = (out / "table.md").read_text()
    assert "| autopilot | T (s) |" in table and "C (%)" in table
    assert (out / "summary.png").stat().st_size > 10_000
    assert "two_agent_hard" in capsys.readouterr().out
