"""Figures: `mtp-sumo plot trial` on a real run."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

from mtp_sumo.cli import main

ROOT = Path(__file__).resolve().parents[1]


def test_plot_trial_writes_a_figure(tmp_path, capsys):
    """A two-trial run of the shipped three-agent Hard scenario with its default controller (MTPnav), then
    its trial 1 plotted: a PNG of real size; a bad folder is one error line."""
    run = tmp_path / "run"
    assert main(["run", str(ROOT / "scenarios/three_agent_hard.yaml"), "--trials", "2", "--out", str(run),
                 "--quiet"]) == 0
    assert (pd.read_csv(run / "results.csv")["controller"] == "mtpnav").all()
    out = tmp_path / "trial1.png"
    assert main(["plot", "trial", str(run), "--trial", "1", "--out", str(out)]) == 0
    assert out.stat().st_size > 20_000
    assert main(["plot", "trial", str(run), "--trial", "7", "--out", str(out)]) == 2
    assert main(["plot", "trial", str(tmp_path), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and all(line.startswith("mtp-sumo: error:") for line in err)
