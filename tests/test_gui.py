"""sumo-gui under Xvfb: the same trials as libsumo, driven over traci."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_gui_run_under_xvfb_matches_libsumo(tmp_path):
    """`--gui` under xvfb-run finishes and writes the same results.csv as the libsumo run."""
    assert shutil.which("xvfb-run"), "xvfb-run is required (make test installs Debian's xvfb)"
    base = [sys.executable, "-m", "mtp_sumo.cli", "run", str(ROOT / "scenarios/two_agent_hard.yaml"),
            "--controller", "autopilot", "--seed", "5", "--quiet"]
    args = [*base, "--trials", "2"]
    gui = subprocess.run(["xvfb-run", "-a", *args, "--gui", "--out", str(tmp_path / "gui")],
                         capture_output=True, text=True, timeout=180)
    assert gui.returncode == 0, gui.stderr[-2000:]
    plain = subprocess.run([*args, "--out", str(tmp_path / "plain")], capture_output=True, text=True, timeout=120)
    assert plain.returncode == 0, plain.stderr[-2000:]
    assert (tmp_path / "gui/results.csv").read_bytes() == (tmp_path / "plain/results.csv").read_bytes()
    # one trial of the run seen again by its number
    one = subprocess.run(["xvfb-run", "-a", *base, "--gui", "--only", "1", "--out", str(tmp_path / "one")],
                         capture_output=True, text=True, timeout=180)
    assert one.returncode == 0, one.stderr[-2000:]
    header, _, second = (tmp_path / "plain/results.csv").read_text().splitlines()
    assert (tmp_path / "one/results.csv").read_text().splitlines() == [header, second]


def test_gui_screenshots_show_the_plan_overlay(tmp_path):
    """`--gui --screenshot` under Xvfb writes non-blank frames in which the planner's plan is drawn."""
    import numpy as np
    from PIL import Image

    shots = tmp_path / "shots"
    proc = subprocess.run(["xvfb-run", "-a", "-s", "-screen 0 1280x1024x24", sys.executable, "-m", "mtp_sumo.cli",
                           "run", str(ROOT / "scenarios/three_agent_hard.yaml"), "--controller", "mpc", "--trials",
                           "1", "--gui", "--screenshot", str(shots), "--out", str(tmp_path / "out"), "--quiet"],
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-2000:]
    frames = sorted(shots.glob("trial000_frame*.png"))
    assert len(frames) > 20
    greens = []
    for frame in frames[::5]:
        img = np.asarray(Image.open(frame).convert("RGB")).astype(int)
        assert img.std() > 10  # not blank
        r, g, b = img[..., 0], img[..., 1], img[..., 2]
        greens.append(int(((g > 150) & (r < 80) & (b < 80)).sum()))  # the ego plan is drawn in green
    assert max(greens) > 200, greens
