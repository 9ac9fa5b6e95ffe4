"""K copies of a network in one SUMO instance (mtp_sumo.network.copies, sim.session.CopiesSession):
the copies are the original's lanes bit for bit, and an episode in any copy, beside other busy copies
and after earlier batches, is identical to the same episode alone in its own SUMO instance."""

from __future__ import annotations

import numpy as np
import pytest
import sumolib

from mtp_sumo.data.config import dataset_intersection, parse_dataset
from mtp_sumo.data.episode import STATUS_COLLISION, STATUS_OK, EpisodeRunner, run_episodes
from mtp_sumo.data.grid import episode_spec, select_ids
from mtp_sumo.network.copies import copied_id, copy_prefix, network_copies, original_id
from mtp_sumo.sim.session import CopiesSession, SnapshotSession

CONFIG = {
    "name": "copies", "n_agents": 3, "seed": 11, "arm_length_m": 500,
    "target_speeds_mps": [5.6, 11.2], "accels_mps2": [1.0, 4.0],
    "start_distance_m": [35, 65], "end_distance_m": 30, "time_limit_s": 60, "shard_size": 50,
    "drivers": {"regime": "decentralized"},
}


def test_ids_map_to_a_copy_and_back_internal_ids_included():
    for sumo_id in ("N2C", "N2C_0", ":C_0", ":C_10_0", "C"):
        copied = copied_id(sumo_id, copy_prefix(3))
        assert copied != sumo_id and original_id(copied, copy_prefix(3)) == sumo_id
    assert copied_id(":C_0_0", "k3.") == ":k3.C_0_0"
    assert original_id("N2C_0", "k3.") == "N2C_0"  # not of that copy: unchanged


def test_every_copy_has_the_original_lanes_bit_for_bit():
    config = parse_dataset(CONFIG)
    original = dataset_intersection(config).net_file
    net = sumolib.net.readNet(str(original), withInternal=True)
    copies = sumolib.net.readNet(str(network_copies(original, 3)), withInternal=True)
    assert len(copies.getEdges(withInternal=True)) == 3 * len(net.getEdges(withInternal=True))
    for j in range(3):
        for edge in net.getEdges(withInternal=True):
            twin = copies.getEdge(copied_id(edge.getID(), copy_prefix(j)))
            for lane, twin_lane in zip(edge.getLanes(), twin.getLanes()):
                assert twin_lane.getID() == copied_id(lane.getID(), copy_prefix(j))
                assert twin_lane.getShape() == lane.getShape() and twin_lane.getLength() == lane.getLength()
        assert copies.getNode(copied_id("C", copy_prefix(j))).getType() == net.getNode("C").getType()


@pytest.fixture(scope="module")
def alone_and_side_by_side():
    """The same 14 episodes: each alone in one SUMO instance, and 5 at a time on 5 copies (3 batches)."""
    config = parse_dataset(CONFIG)
    intersection = dataset_intersection(config)
    specs = [episode_spec(config, int(i)) for i in select_ids(config, 14)]
    alone = EpisodeRunner(config, SnapshotSession(intersection, config.step_s, snapshot_seed=config.seed))
    try:
        reference = [alone.run(s) for s in specs]
    finally:
        alone.close()
    copies = EpisodeRunner(config, CopiesSession(intersection, config.step_s, n_copies=5, snapshot_seed=config.seed))
    try:
        got = run_episodes(copies, specs)
        again = run_episodes(copies, specs[::-1])[::-1]  # other copies, other neighbours, later batches
    finally:
        copies.close()
    return reference, got, again


def test_episodes_side_by_side_are_identical_to_episodes_alone(alone_and_side_by_side):
    reference, got, again = alone_and_side_by_side
    statuses = {r.status for r in reference}
    assert STATUS_OK in statuses and STATUS_COLLISION in statuses, statuses  # both outcomes are covered
    for ref, a, b in zip(reference, got, again):
        for res in (a, b):
            assert (res.status, res.reason, res.mode_key, res.windings) == (ref.status, ref.reason, ref.mode_key,
                                                                            ref.windings)
            assert np.array_equal(res.traj, ref.traj) and np.array_equal(res.time_s, ref.time_s), ref.spec.episode_id


def test_an_injected_failure_in_a_batch_fails_alone_then_recovers_on_retry(copies_runner):
    specs, runner = copies_runner(CONFIG, 4)
    clean = run_episodes(runner, specs)
    bad = specs[1].episode_id
    recovered = run_episodes(runner, specs, inject_failures={bad: 1})
    failed = run_episodes(runner, specs, inject_failures={bad: 2})
    for i, (c, r, f) in enumerate(zip(clean, recovered, failed)):
        assert np.array_equal(c.traj, r.traj) and c.status == r.status
        if i == 1:
            assert f.status == "failed" and "injected failure (attempt 2)" in f.reason and "2 attempts" in f.reason
        else:
            assert np.array_equal(c.traj, f.traj) and c.status == f.status


def test_a_copy_refuses_move_to_and_its_owner_holds_no_vehicles():
    config = parse_dataset(CONFIG)
    session = CopiesSession(dataset_intersection(config), config.step_s, n_copies=2)
    try:
        with pytest.raises(TypeError, match="moveToXY"):
            session.copies[0].move_to("a0", 0.0, 0.0, 0.0, 1.0)
        with pytest.raises(TypeError, match="copies"):
            session.add_vehicle(None)
    finally:
        session.close()
