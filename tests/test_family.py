"""A family of varied four-arm junctions (mtp_sumo.network.family) and training on several datasets at once."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mtp_sumo.cli import main
from mtp_sumo.data.config import load_dataset_config
from mtp_sumo.data.generate import generate
from mtp_sumo.data.windows import DATASET_ID_STRIDE, load_splits
from mtp_sumo.network import resolve_intersection
from mtp_sumo.network.family import draw_family, write_family

from test_windows import write_fake_store


def test_members_are_reproducible_and_within_their_ranges():
    a, b = draw_family(5, seed=3), draw_family(5, seed=3)
    assert a == b and a != draw_family(5, seed=4)
    for m in a:
        for direction, compass in zip(m.arm_directions_deg, (-90.0, 0.0, 90.0, 180.0)):
            assert abs(direction - compass) <= 20.0
        assert 2.9 <= m.lane_width_m <= 3.7 and 4.0 <= m.corner_radius_m <= 14.0
    with pytest.raises(ValueError, match="max_skew_deg"):
        draw_family(2, max_skew_deg=50.0)


def test_every_member_is_a_four_arm_junction_with_its_drawn_arm_directions(tmp_path):
    members = draw_family(3, seed=1)
    family = write_family(tmp_path / "fam", members)
    for member, entry in zip(members, family["members"]):
        intersection = resolve_intersection(tmp_path / "fam" / entry["net_file"], "C")
        assert [arm.name for arm in intersection.arms] == ["south", "east", "north", "west"]
        for arm, drawn in zip(intersection.arms, member.arm_directions_deg):
            gap = (math.degrees(arm.angle_rad) - drawn + 180.0) % 360.0 - 180.0
            assert abs(gap) < 1.0, (arm.name, math.degrees(arm.angle_rad), drawn)
        assert len(intersection.movements) == 12


def test_family_datasets_generate_and_train_together_each_split_as_alone(tmp_path, repo_root, monkeypatch):
    monkeypatch.setenv("MTP_SUMO_CACHE", str(tmp_path / "cache"))
    assert main(["network", "family", str(tmp_path / "fam"), "--count", "2", "--seed", "5",
                 "--dataset", str(repo_root / "scenarios/datasets/two_agent.yaml")]) == 0
    family = json.loads((tmp_path / "fam" / "family.json").read_text())
    dirs = []
    for entry in family["members"]:
        config = load_dataset_config(tmp_path / "fam" / entry["dataset"])
        out = tmp_path / "data" / config.name
        summary = generate(config, out, workers=1, limit=24, progress=False, copies=4)
        assert summary.episodes > 10
        dirs.append(out)
    alone_episodes, alone = load_splits(dirs[0])
    joined_episodes, joined = load_splits(dirs)
    assert len(joined_episodes) == len(alone_episodes) + len(load_splits(dirs[1])[0])
    first = joined["test"].rows[joined_episodes.episode_ids[joined["test"].rows] < DATASET_ID_STRIDE]
    np.testing.assert_array_equal(np.unique(joined_episodes.episode_ids[first]),
                                  np.unique(alone_episodes.episode_ids[alone["test"].rows]))
    assert np.any(joined_episodes.episode_ids >= DATASET_ID_STRIDE)
    ckpt = tmp_path / "mtp-family.pt"
    assert main(["train", "--data", *map(str, dirs), "--model", "mtp-fc", "--out", str(ckpt), "--steps", "3",
                 "--batch-size", "8", "--eval-every", "3", "--val-windows", "10", "--quiet"]) == 0
    card = json.loads(ckpt.with_suffix(".json").read_text())
    assert [d["path"] for d in card["datasets"]] == [str(d) for d in dirs]
    assert card["dataset"]["path"] == str(dirs[0])


def test_training_sets_of_different_agent_counts_do_not_mix(tmp_path, monkeypatch):
    monkeypatch.setenv("MTP_SUMO_CACHE", str(tmp_path / "cache"))
    two = write_fake_store(tmp_path / "two", n_agents=2, episodes=10, steps=60)
    three = write_fake_store(tmp_path / "three", n_agents=3, episodes=10, steps=60)
    from mtp_sumo.data.windows import DataError

    with pytest.raises(DataError, match="one agent count"):
        load_splits([two, three])
