"""sumo-gui under Xvfb: the same trials as libsumo, driven over traci."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_gui_run_under_xvfb_matches_libsumo(tmp_path):
    """`--gui` under xvfb-run finishes and writes the same results.csv as the libsumo run."""
    assert shutil.which("xvfb-run"), "xvfb-run is required (make test installs Debian's xvfb)"
    args = [sys.executable, "-m", "mtp_sumo.cli", "run", str(ROOT / "scenarios/two_agent_hard.yaml"),
            "--controller", "autopilot", "--trials", "2", "--seed", "5", "--quiet"]
    gui = subprocess.run(["xvfb-run", "-a", *args, "--gui", "--out", str(tmp_path / "gui")],
                         capture_output=True, text=True, timeout=180)
    assert gui.returncode == 0, gui.stderr[-2000:]
    plain = subprocess.run([*args, "--out", str(tmp_path / "plain")], capture_output=True, text=True, timeout=120)
    assert plain.returncode == 0, plain.stderr[-2000:]
    assert (tmp_path / "gui/results.csv").read_bytes() == (tmp_path / "plain/results.csv").read_bytes()
