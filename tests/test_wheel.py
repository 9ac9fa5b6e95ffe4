"""The package as a user installs it: the wheel and the sdist carry the bundled models, the bundled
network and its sources, and the shipped scenarios, and the installed package runs outside the
repository.

The wheel is built without a network (``pip wheel --no-build-isolation``, hatchling from the test
extra) and installed with ``--no-deps --target`` onto this venv's dependencies; every command then
runs from a folder outside the checkout with ``PYTHONPATH`` set to the install, so that the
installed copy (not the checkout) is what is imported. numba's JIT is off in these runs
(``NUMBA_DISABLE_JIT=1``): a fresh install has no compiled kernels and compiling them costs about a
minute and a half of CPU, while what is tested here is that the package finds its data; the kernels
are tested elsewhere, and the results are the same either way.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tarfile
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--quiet",
                    "-w", str(out), str(ROOT)], check=True, capture_output=True)
    (found,) = out.glob("mtp_sumo-*.whl")
    return found


@pytest.fixture(scope="module")
def installed(wheel, tmp_path_factory) -> dict:
    """The wheel installed into a folder of its own, and an environment that imports it from there."""
    base = tmp_path_factory.mktemp("installed")
    site = base / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--quiet", "--target", str(site),
                    str(wheel)], check=True, capture_output=True)
    work = base / "work"  # outside the repository: nothing found by a relative path
    work.mkdir()
    env = {**os.environ, "PYTHONPATH": str(site), "MTP_SUMO_CACHE": str(base / "cache"),
           "NUMBA_DISABLE_JIT": "1"}
    env.pop("NUMBA_CACHE_DIR", None)
    return {"site": site, "work": work, "env": env, "cache": base / "cache"}


def _run(installed: dict, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], cwd=installed["work"], env=installed["env"],
                          capture_output=True, text=True, timeout=timeout)


def test_wheel_carries_models_networks_and_scenarios(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for needed in ("mtp_sumo/models/mtp-3agents.pt", "mtp_sumo/models/mtp-3agents.json",
                   "mtp_sumo/models/mtp-fc-4agents.pt", "mtp_sumo/networks/cross.net.xml",
                   "mtp_sumo/networks/cross.nod.xml", "mtp_sumo/networks/cross.edg.xml",
                   "mtp_sumo/networks/cross.con.xml", "mtp_sumo/networks/examples/tls_two_lane.net.xml",
                   "mtp_sumo/scenarios/three_agent_hard.yaml", "mtp_sumo/scenarios/datasets/two_agent.yaml",
                   "mtp_sumo/scenarios/real/drt_t_junction.yaml", "mtp_sumo/scenarios/flows/cross_medium.yaml",
                   "mtp_sumo/scenarios/datasets/flows_cross.yaml",
                   "mtp_sumo/scenarios/examples/byo_tls_two_lane.yaml"):
        assert needed in names, needed
    shipped = {p.relative_to(ROOT).as_posix() for folder in ("networks", "scenarios")
               for p in (ROOT / folder).rglob("*") if p.is_file() and ".mtp_sumo_cache" not in p.parts}
    assert {f"mtp_sumo/{name}" for name in shipped} <= names
    assert not [n for n in names if "__pycache__" in n or n.endswith((".nbi", ".nbc", ".last.pt"))]
    metadata = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith(".dist-info/METADATA"))).decode()
    assert "License-Expression: MIT" in metadata and "Requires-Dist: sumo-data==1.28.0" in metadata
    assert "Provides-Extra: ray" in metadata and "Requires-Dist: ray" in metadata
    assert not [line for line in metadata.splitlines()
                if line.startswith("Requires-Dist: ray") and "extra ==" not in line]  # ray only as an extra


def test_sdist_carries_tests_and_data(tmp_path):
    subprocess.run([sys.executable, "-m", "hatchling", "build", "-t", "sdist", "-d", str(tmp_path)], cwd=ROOT,
                   check=True, capture_output=True)
    (sdist,) = tmp_path.glob("mtp_sumo-*.tar.gz")
    names = {n.split("/", 1)[1] for n in tarfile.open(sdist).getnames() if "/" in n}
    for needed in ("LICENSE", "pyproject.toml", "tests/conftest.py", "tests/data/three_agent_scene.json",
                   "networks/cross.net.xml", "scenarios/three_agent_hard.yaml", "mtp_sumo/models/mtp-3agents.pt"):
        assert needed in names, needed


def test_installed_wheel_runs_mtpnav_outside_the_repository(installed):
    proc = _run(installed, "-m", "mtp_sumo", "run", "three_agent_hard", "--trials", "1", "--out", "run")
    assert proc.returncode == 0, proc.stderr
    assert "mtpnav: 1 trials" in proc.stdout
    results = (installed["work"] / "run" / "results.csv").read_text()
    assert "arrived" in results or "collision" in results
    # the console script the wheel installs runs the same package
    script = installed["site"] / "bin" / "mtp-sumo"
    proc = subprocess.run([sys.executable, str(script), "scenarios"], cwd=installed["work"], env=installed["env"],
                          capture_output=True, text=True)
    assert proc.returncode == 0 and "three_agent_hard" in proc.stdout and "datasets/two_agent" in proc.stdout
    assert str(installed["site"]) in proc.stdout  # listed from the installed package


def test_installed_wheel_network_info_and_generate(installed):
    proc = _run(installed, "-m", "mtp_sumo", "network", "info")
    assert proc.returncode == 0, proc.stderr
    assert "movement south->north (straight)" in proc.stdout
    assert str(installed["site"] / "mtp_sumo" / "networks" / "cross.net.xml") in proc.stdout
    proc = _run(installed, "-m", "mtp_sumo", "generate", "datasets/two_agent", "--out", "two", "--limit", "4",
                "--workers", "1", "--quiet")
    assert proc.returncode == 0, proc.stderr
    assert (installed["work"] / "two" / "manifest.json").is_file()
    # the dataset's long-arm net was built into the cache, not into the package
    assert list((installed["cache"] / "networks").glob("cross_arms*.net.xml"))
    package = installed["site"] / "mtp_sumo"
    assert sorted(p.name for p in (package / "networks").glob("*.net.xml")) == ["cross.net.xml"]
    assert not list(package.rglob(".mtp_sumo_cache")) and not list(package.rglob("*.nbi"))
    # the bundled cards' recipes, read from the installed package; the plan never writes into it
    proc = _run(installed, "-m", "mtp_sumo", "reproduce", "--dry-run")
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.startswith("64 commands for 12 checkpoints") and "each run in out/reproduce:" in proc.stdout
    proc = _run(installed, "-m", "mtp_sumo", "reproduce", "--out", str(package / "models"), "--only", "gru-2agents")
    assert proc.returncode == 2 and "is inside the package" in proc.stderr and not (package / "models" / "data").exists()


def test_installed_wheel_gym_make(installed):
    code = (
        "import gymnasium as gym, numpy as np, mtp_sumo, mtp_sumo.env\n"
        "print(mtp_sumo.__file__)\n"
        "env = gym.make('mtp_sumo/Intersection-v0', scenario='three_agent_hard')\n"
        "obs, info = env.reset(seed=0)\n"
        "obs, reward, terminated, truncated, info = env.step(np.zeros(env.action_space.shape, np.float32))\n"
        "print('obs', obs.shape, env.observation_space.contains(obs))\n"
        "env.close()\n")
    proc = _run(installed, "-c", code)
    assert proc.returncode == 0, proc.stderr
    first, second = proc.stdout.strip().splitlines()[-2:]
    assert first.startswith(str(installed["site"]))
    assert second.endswith("True")


def test_shipped_scenario_by_name_and_missing_name_is_one_line(tmp_path, monkeypatch):
    from mtp_sumo.cli import main
    from mtp_sumo.config import load_scenario

    monkeypatch.chdir(tmp_path)  # names resolve from anywhere
    assert load_scenario("three_agent_hard").name == "three_agent_hard"
    assert load_scenario("three_agent_hard.yaml").name == "three_agent_hard"
    assert load_scenario("real/drt_t_junction").name == "real_drt_t_junction"
    proc = subprocess.run([sys.executable, "-m", "mtp_sumo", "run", "no_such_scenario"], capture_output=True,
                          text=True, cwd=tmp_path)
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "mtp-sumo: error: scenario file not found: no_such_scenario (neither a file nor a shipped name; "
        "`mtp-sumo scenarios` lists the shipped ones)"]
    assert main(["scenarios", "--paths"]) == 0


def test_ray_executor_without_ray_is_one_line(monkeypatch, capsys, tmp_path):
    from mtp_sumo.cli import main

    monkeypatch.setitem(sys.modules, "ray", None)  # import ray raises ImportError, as where it is not installed
    assert main(["benchmark", "two_agent_easy", "--trials", "1", "--workers", "2", "--executor", "ray",
                 "--out", str(tmp_path / "bench"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["mtp-sumo: error: --executor ray needs Ray, an optional extra: pip install 'mtp-sumo[ray]'"]


@pytest.mark.parametrize("content", [b"name: caf\xe9\n", b"\x00\x01\xff\xfe binary"])
def test_non_utf8_scenario_and_dataset_config_are_one_line(tmp_path, capsys, content):
    from mtp_sumo.cli import main

    bad = tmp_path / "bad.yaml"
    bad.write_bytes(content)
    for argv in (["run", str(bad)], ["generate", str(bad), "--out", str(tmp_path / "out")]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and str(bad) in err[0] and "is not UTF-8 text" in err[0], err
