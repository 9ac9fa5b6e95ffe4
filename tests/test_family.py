"""A family of varied junctions (mtp_sumo.network.family: four-arm and T, one or two lanes) and training on
several datasets at once."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mtp_sumo.cli import main
from mtp_sumo.data.config import load_dataset_config
from mtp_sumo.data.generate import generate
from mtp_sumo.data.store import open_dataset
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


def test_the_default_draws_are_those_of_four_arm_one_lane_families():
    """Arms and lanes come from their own stream: with the defaults the members (and so their nets and the
    datasets generated on them) are those drawn before T junctions and lane counts existed."""
    plain = draw_family(6, seed=0)
    varied = draw_family(6, seed=0, three_arm_fraction=0.5, lane_counts=(1, 2))
    for a, b in zip(plain, varied):
        assert a.missing_arm is None and a.lanes == 1
        assert (a.arm_directions_deg, a.lane_width_m, a.corner_radius_m) == (
            b.arm_directions_deg, b.lane_width_m, b.corner_radius_m)
    assert plain[0].describe() == {"index": 0, "arm_directions_deg": plain[0].arm_directions_deg,
                                   "lane_width_m": plain[0].lane_width_m,
                                   "corner_radius_m": plain[0].corner_radius_m, "arm_length_m": 500.0}
    assert {m.missing_arm for m in draw_family(40, seed=2, three_arm_fraction=1.0)} == {1, 2, 3}
    assert {m.lanes for m in draw_family(40, seed=2, lane_counts=(1, 2))} == {1, 2}
    with pytest.raises(ValueError, match="lane counts"):
        draw_family(2, lane_counts=(3,))
    with pytest.raises(ValueError, match="three_arm_fraction"):
        draw_family(2, three_arm_fraction=1.5)


def test_t_junction_and_two_lane_members_build_with_their_arms_and_lanes(tmp_path, repo_root):
    members = draw_family(12, seed=1, three_arm_fraction=0.5, lane_counts=(1, 2))
    t_two = next(m for m in members if m.missing_arm is not None and m.lanes == 2)
    cross_two = next(m for m in members if m.missing_arm is None and m.lanes == 2)
    family = write_family(tmp_path / "fam", [t_two, cross_two], repo_root / "scenarios/datasets/four_agent.yaml")
    t_entry, cross_entry = family["members"]
    t = resolve_intersection(tmp_path / "fam" / t_entry["net_file"], "C")
    assert tuple(a.index for a in t.arms) == t_two.arm_slots and len(t.arms) == 3
    assert len(t.movements) == 6
    assert "dataset_skipped" in t_entry and "dataset" not in t_entry  # four agents do not fit a T
    cross = resolve_intersection(tmp_path / "fam" / cross_entry["net_file"], "C")
    assert len(cross.movements) == 12
    for (o, d), movement in cross.movements.items():
        lane = int(movement.approach_lane.rsplit("_", 1)[1])
        assert lane == (1 if (d - o) % 4 == 3 else 0), (o, d, movement.approach_lane)  # left turns: inner lane
    assert "dataset" in cross_entry


def test_a_t_junction_dataset_uses_its_three_arms(tmp_path, repo_root, monkeypatch):
    monkeypatch.setenv("MTP_SUMO_CACHE", str(tmp_path / "cache"))
    member = next(m for m in draw_family(12, seed=1, three_arm_fraction=0.5) if m.missing_arm is not None)
    family = write_family(tmp_path / "fam", [member], repo_root / "scenarios/datasets/three_agent.yaml")
    config = load_dataset_config(tmp_path / "fam" / family["members"][0]["dataset"])
    assert config.arm_slots == member.arm_slots and config.expected_episodes is None
    summary = generate(config, tmp_path / "t", workers=1, limit=16, progress=False, copies=4)
    assert summary.episodes + summary.pruned_collisions + summary.failed == 16 and summary.episodes > 8
    episodes = open_dataset(tmp_path / "t").episodes_table()
    origins = np.array(episodes["origins"].tolist())
    destinations = np.array(episodes["destinations"].tolist())
    used = set(origins.ravel()) | set(destinations.ravel())
    assert member.missing_arm not in used and used <= set(member.arm_slots)
    assert (origins[:, 0] == 0).all()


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
    # --data-repeat weights a folder: its training windows enter each epoch that many times
    weighted = tmp_path / "mtp-family-weighted.pt"
    assert main(["train", "--data", *map(str, dirs), "--data-repeat", "3", "1", "--model", "mtp-fc", "--out",
                 str(weighted), "--steps", "3", "--batch-size", "8", "--eval-every", "3", "--val-windows", "10",
                 "--quiet"]) == 0
    weighted_card = json.loads(weighted.with_suffix(".json").read_text())
    first_alone = len(alone["train"])
    assert weighted_card["train"]["train_windows"] == card["train"]["train_windows"] + 2 * first_alone
    assert weighted_card["train"]["config"]["data_repeats"] == [3, 1]
    assert main(["train", "--data", *map(str, dirs), "--data-repeat", "2", "--out", str(tmp_path / "bad.pt"),
                 "--steps", "1", "--quiet"]) == 2


def test_training_sets_of_different_agent_counts_do_not_mix(tmp_path, monkeypatch):
    monkeypatch.setenv("MTP_SUMO_CACHE", str(tmp_path / "cache"))
    two = write_fake_store(tmp_path / "two", n_agents=2, episodes=10, steps=60)
    three = write_fake_store(tmp_path / "three", n_agents=3, episodes=10, steps=60)
    from mtp_sumo.data.windows import DataError

    with pytest.raises(DataError, match="one agent count"):
        load_splits([two, three])


def test_network_family_cli_draws_t_junctions_and_two_lanes(tmp_path, repo_root, capsys):
    assert main(["network", "family", str(tmp_path / "fam"), "--count", "2", "--seed", "3",
                 "--three-arm-fraction", "1", "--lanes", "2",
                 "--dataset", str(repo_root / "scenarios/datasets/four_agent.yaml")]) == 0
    out = capsys.readouterr().out
    assert out.count("T (no ") == 2 and out.count("2 lanes each way") == 2
    assert out.count("no dataset: 4 agents do not fit a junction with 3 arms") == 2
    assert main(["network", "family", str(tmp_path / "bad"), "--lanes", "3"]) == 2
    assert "lane counts must be 1 or 2" in capsys.readouterr().err
