"""Networks: building the bundled cross, deriving unsignalised copies of a user's net, geometry.

Everything here runs the real netconvert/netgenerate, sumolib and libsumo (each SUMO run is a
few hundred steps, the whole file takes seconds). User nets are copied into ``tmp_path`` first;
derived copies go to the user's cache folder (``$MTP_SUMO_CACHE`` where a test sets it).
"""

from __future__ import annotations

import dataclasses
import json
import math
import shlex
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pytest
import sumolib

from mtp_sumo.network import GeometryError, load_intersection, resolve_intersection
from mtp_sumo.network.build import NetworkError, build_network, derive_unsignalised, networks_dir
from mtp_sumo.sumo_tools import sumo_binary

REPO = Path(__file__).resolve().parents[1]
NETWORKS_DIR = networks_dir()
EXAMPLES = NETWORKS_DIR / "examples"
EXAMPLE_NET = EXAMPLES / "tls_two_lane.net.xml"
NETCONVERT_FLAGS = ["--no-turnarounds", "true", "--offset.disable-normalization", "true"]

# (origin, destination) -> turn, for right-hand traffic. Arms: 0 south, 1 east, 2 north, 3 west.
# From the south a car heads north: east is on its right, west on its left.
EXPECTED_TURNS = {
    (0, 1): "right", (0, 2): "straight", (0, 3): "left",
    (1, 2): "right", (1, 3): "straight", (1, 0): "left",
    (2, 3): "right", (2, 0): "straight", (2, 1): "left",
    (3, 0): "right", (3, 1): "straight", (3, 2): "left",
}


# --------------------------------------------------------------------------- helpers
def junction_connections(net, junction_id: str) -> list:
    """The connections from the junction's normal incoming edges (one per lane-to-lane link)."""
    node = net.getNode(junction_id)
    return [c for e in node.getIncoming() if e.getFunction() != "internal"
            for conns in e.getOutgoing().values() for c in conns]


def has_tls(net_file: Path, junction_id: str) -> bool:
    net = sumolib.net.readNet(str(net_file), withPrograms=True)
    return any(link[0].getEdge().getToNode().getID() == junction_id
               for tls in net.getTrafficLights() for link in tls.getConnections())


def turn_by_geometry(movement) -> str:
    """Turn from the path's own headings: the approach's last segment vs the exit's first one."""
    h_in = movement.heading(movement.stop_line_s - 0.5)
    h_out = movement.heading(movement.exit_s + 0.5)
    delta = (float(h_out - h_in) + math.pi) % (2 * math.pi) - math.pi
    if abs(delta) < math.radians(45):
        return "straight"
    return "left" if delta > 0 else "right"


def junction_collisions(intersection, a: tuple[int, int], b: tuple[int, int], speed_mps: float = 10.0) -> list:
    """Send two cars on movements ``a`` and ``b`` so that both reach their conflict zone together.

    No yielding anywhere: vType with jmIgnoreJunctionFoeProb=1, speedMode 32 (every check off), on
    the (derived) net with pass="true" connections. Returns SUMO's junction collisions.
    """
    import libsumo

    zone = intersection.conflict(a, b)
    # no zone (the control case): both start as far before the junction as on the bundled net
    starts = (zone.a_in_s, zone.b_in_s) if zone is not None else tuple(
        intersection.movements[k].stop_line_s + 5.0 for k in (a, b))
    tmp = Path(tempfile.mkdtemp(prefix="mtp_test_"))
    vtypes = tmp / "vtypes.add.xml"
    vtypes.write_text('<additional><vType id="t" vClass="passenger" length="5" width="1.8" speedDev="0" '
                      'jmIgnoreJunctionFoeProb="1" maxSpeed="20"/></additional>\n')
    libsumo.start(["sumo", "-n", str(intersection.net_file), "-a", str(vtypes), "--step-length", "0.1",
                   "--collision.check-junctions", "true", "--collision.mingap-factor", "0",
                   "--collision.action", "warn", "--no-step-log", "true", "--no-warnings", "true",
                   "--time-to-teleport", "-1"])
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        for i, (key, s_in) in enumerate(zip((a, b), starts)):
            m = intersection.movements[key]
            libsumo.route.add(f"r{i}", list(m.edges))
            libsumo.vehicle.add(f"v{i}", f"r{i}", typeID="t", departLane=m.lanes[0].rsplit("_", 1)[1],
                                departPos=f"{s_in - 4 * speed_mps:.2f}", departSpeed=f"{speed_mps}")
        found = []
        for step in range(150):
            libsumo.simulationStep()
            if step == 0:
                for vid in ("v0", "v1"):
                    libsumo.vehicle.setSpeedMode(vid, 32)
                    libsumo.vehicle.setSpeed(vid, speed_mps)
            found += [c for c in libsumo.simulation.getCollisions() if c.type == "junction"]
        return found
    finally:
        libsumo.close()


def netconvert_nodes_edges(folder: Path, nodes: list[str], edges: list[str], name: str = "x",
                           extra: list[str] = ()) -> Path:
    """Write ``nodes`` and ``edges`` (XML elements) as ``name.nod.xml`` / ``name.edg.xml`` in ``folder``
    and build ``name.net.xml`` from them with netconvert; returns the net."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / f"{name}.nod.xml").write_text("<nodes>\n" + "\n".join(nodes) + "\n</nodes>\n")
    (folder / f"{name}.edg.xml").write_text("<edges>\n" + "\n".join(edges) + "\n</edges>\n")
    subprocess.run([sumo_binary("netconvert"), "-n", f"{name}.nod.xml", "-e", f"{name}.edg.xml",
                    "-o", f"{name}.net.xml", *NETCONVERT_FLAGS, *extra], cwd=folder, check=True, capture_output=True)
    return folder / f"{name}.net.xml"


def write_cross(folder: Path, rotation_deg: float = 0.0, lanes: int = 1, node_type: str = "priority",
                arm_m: float = 100.0, centre=(0.0, 0.0), extra: list[str] = (), speed_mps: float = 13.89) -> Path:
    """A four-way junction "X" with arms A, B, C, D at -90, 0, 90, 180 deg (+ rotation); returns the net."""
    nodes = [f'<node id="X" x="{centre[0]}" y="{centre[1]}" type="{node_type}"/>']
    edges = []
    for name, base in zip("ABCD", (-90, 0, 90, 180)):
        ang = math.radians(base + rotation_deg)
        nodes.append(f'<node id="{name}" x="{centre[0] + arm_m * math.cos(ang):.2f}" '
                     f'y="{centre[1] + arm_m * math.sin(ang):.2f}" type="dead_end"/>')
        edges.append(f'<edge id="{name}2X" from="{name}" to="X" numLanes="{lanes}" speed="{speed_mps}"/>')
        edges.append(f'<edge id="X2{name}" from="X" to="{name}" numLanes="{lanes}" speed="{speed_mps}"/>')
    return netconvert_nodes_edges(folder, nodes, edges, extra=extra)


def write_split_cross(folder: Path, near_m: float = 15.0, far_m: float = 115.0, tls_arm: str | None = None,
                      bend_deg: float = 10.0, centre=(0.0, 0.0), rotation_deg: float = 0.0,
                      speed_mps: float = 13.89) -> Path:
    """A four-way junction "X" whose every arm is two edges, as on an OSM map: X - (near_m) - node "Ai"
    where a side road joins (a real junction, priority; traffic lights on ``tls_arm``'s) - the rest of
    the road, bent by ``bend_deg`` at Ai, to a dead end "A" ``far_m`` from X. Arms A, B, C, D at -90, 0,
    90, 180 deg (+ rotation) around ``centre``."""
    nodes = [f'<node id="X" x="{centre[0]}" y="{centre[1]}" type="priority"/>']
    edges = []
    for name, base in zip("ABCD", (-90, 0, 90, 180)):
        a = math.radians(base + rotation_deg)
        mid = (centre[0] + near_m * math.cos(a), centre[1] + near_m * math.sin(a))
        b = a + math.radians(bend_deg)
        end = (mid[0] + (far_m - near_m) * math.cos(b), mid[1] + (far_m - near_m) * math.sin(b))
        side = (mid[0] + 60 * math.cos(a + math.pi / 2), mid[1] + 60 * math.sin(a + math.pi / 2))
        kind = "traffic_light" if name == tls_arm else "priority"
        nodes += [f'<node id="{name}i" x="{mid[0]:.2f}" y="{mid[1]:.2f}" type="{kind}"/>',
                  f'<node id="{name}" x="{end[0]:.2f}" y="{end[1]:.2f}" type="dead_end"/>',
                  f'<node id="{name}s" x="{side[0]:.2f}" y="{side[1]:.2f}" type="dead_end"/>']
        for u, v in ((name, f"{name}i"), (f"{name}i", "X"), (f"{name}s", f"{name}i")):
            edges.append(f'<edge id="{u}2{v}" from="{u}" to="{v}" numLanes="1" speed="{speed_mps}"/>')
            edges.append(f'<edge id="{v}2{u}" from="{v}" to="{u}" numLanes="1" speed="{speed_mps}"/>')
    return netconvert_nodes_edges(folder, nodes, edges)


@pytest.fixture
def example_net(tmp_path) -> Path:
    """A private copy of networks/examples/tls_two_lane.net.xml (its derived copy lands in tmp_path)."""
    return Path(shutil.copy(EXAMPLE_NET, tmp_path / EXAMPLE_NET.name))


@pytest.fixture(scope="module")
def grid_net(tmp_path_factory) -> Path:
    """A 3x3 netgenerate grid, two lanes each way, traffic lights guessed (centre B1 is signalised)."""
    folder = tmp_path_factory.mktemp("grid")
    subprocess.run([sumo_binary("netgenerate"), "--grid", "--grid.number", "3", "--grid.length", "150",
                    "--default.lanenumber", "2", "--tls.guess", "true", "--no-turnarounds", "true",
                    "-o", "grid.net.xml"], cwd=folder, check=True, capture_output=True)
    return folder / "grid.net.xml"


# --------------------------------------------------------------------------- the bundled net
def test_build_network_is_reproducible_and_matches_committed_net(tmp_path):
    for sub in ("a", "b"):
        (tmp_path / sub).mkdir()
        build_network(NETWORKS_DIR, "cross", tmp_path / sub / "cross.net.xml")
    first = (tmp_path / "a" / "cross.net.xml").read_bytes()
    assert first == (tmp_path / "b" / "cross.net.xml").read_bytes()
    assert first == (NETWORKS_DIR / "cross.net.xml").read_bytes()
    assert b"generated on" not in first


def test_build_network_reports_missing_sources(tmp_path):
    with pytest.raises(NetworkError, match="missing network source"):
        build_network(tmp_path, "nothing")


def test_bundled_junction_is_right_before_left_with_every_connection_passing():
    net = sumolib.net.readNet(str(NETWORKS_DIR / "cross.net.xml"), withInternal=True, withPrograms=True)
    assert net.getNode("C").getType() == "right_before_left"
    conns = junction_connections(net, "C")
    assert len(conns) == 12
    assert {c.getState() for c in conns} == {"M"}
    assert not net.getTrafficLights()
    # already unsignalised: used as it is, no copy
    assert derive_unsignalised(NETWORKS_DIR / "cross.net.xml", "C") == NETWORKS_DIR / "cross.net.xml"


def test_bundled_arms_in_order(intersection):
    assert [a.name for a in intersection.arms] == ["south", "east", "north", "west"]
    assert [(a.in_edge, a.out_edge) for a in intersection.arms] == [
        ("S2C", "C2S"), ("E2C", "C2E"), ("N2C", "C2N"), ("W2C", "C2W")]
    assert [round(math.degrees(a.angle_rad)) for a in intersection.arms] == [-90, 0, 90, 180]
    assert intersection.centre == (0.0, 0.0)
    assert intersection.arm_of_edge("W2C") == 3 and intersection.arm_of_edge("nope") is None


def test_bundled_movements_and_turn_names(intersection):
    assert len(intersection.movements) == 12
    for key, m in intersection.movements.items():
        assert m.turn == EXPECTED_TURNS[key], key
        assert turn_by_geometry(m) == m.turn, key
        assert m.edges == (intersection.arms[key[0]].in_edge, intersection.arms[key[1]].out_edge)
    assert intersection.movement("south", "east").turn == "right"
    assert intersection.movement("south", "west").turn == "left"
    with pytest.raises(GeometryError, match="no movement"):
        intersection.movement("south", "south")


def _check_path(net, m, internal_lanes: int | None = None):
    """Continuous polyline, lane offsets = running sum of SUMO lane lengths, junction bounds."""
    lanes = m.lanes
    assert lanes[0][0] != ":" and lanes[-1][0] != ":" and all(l.startswith(":") for l in lanes[1:-1])
    if internal_lanes is not None:
        assert len(lanes) == 2 + internal_lanes, lanes
    running = 0.0
    for prev, lane in zip(lanes, lanes[1:]):
        end, start = net.getLane(prev).getShape()[-1], net.getLane(lane).getShape()[0]
        assert math.dist(end[:2], start[:2]) < 0.05, (prev, lane)
        running += net.getLane(prev).getLength()
        assert m.lane_offsets_m[lane] == pytest.approx(running, abs=0.5), lane
    assert m.lane_offsets_m[lanes[0]] == 0.0
    assert m.stop_line_s == m.lane_offsets_m[lanes[1]]
    assert m.exit_s == m.lane_offsets_m[lanes[-1]]
    assert m.length_m == pytest.approx(running + net.getLane(lanes[-1]).getLength(), abs=0.5)
    seg = np.linalg.norm(np.diff(m.xy, axis=0), axis=1)
    assert np.all(seg > 0) and np.allclose(np.diff(m.s), seg)
    # densely sampled, consecutive points are never further apart than the sampling step
    pts = m.position(np.arange(0.0, m.length_m, 0.5))
    assert np.linalg.norm(np.diff(pts, axis=0), axis=1).max() <= 0.5 + 1e-6
    assert m.stop_line_s < m.centre_s < m.exit_s


def test_bundled_paths_are_continuous_with_internal_lengths(intersection):
    net = sumolib.net.readNet(str(intersection.net_file), withInternal=True)
    expected = {"straight": 22.4, "left": 20.6, "right": 15.5}  # radius 8, one lane each way
    for m in intersection.movements.values():
        _check_path(net, m, internal_lanes=1)
        assert m.stop_line_s == pytest.approx(88.8, abs=0.05)
        assert m.exit_s - m.stop_line_s == pytest.approx(expected[m.turn], abs=0.3), m.key
        assert m.length_m == pytest.approx(m.exit_s + 88.8, abs=0.05)


def test_compiled_projection_gives_the_numpy_definitions_bits(intersection, tmp_path):
    """``Movement.project`` (a compiled loop) returns exactly the numpy reference's arc lengths: near the paths,
    far off them, on segment ends (ties), for any input shape, on the bundled cross and on a turned net of
    split edges (many segments)."""
    import reference

    rng = np.random.default_rng(11)
    nets = [intersection, resolve_intersection(write_split_cross(tmp_path), "X")]
    for inter in nets:
        for m in inter.movements.values():
            near = m.xy[rng.integers(0, len(m.xy), 400)] + rng.normal(0.0, 2.0, (400, 2))
            for xy in (near, rng.uniform(-150, 150, (400, 2)), m.xy, near.reshape(20, 20, 2), near[0]):
                got, want = m.project(xy), reference.project(m, xy)
                assert got.shape == want.shape and np.array_equal(got, want)
    assert max(len(m.xy) for m in nets[1].movements.values()) > 6


def test_bundled_conflict_zones(intersection):
    conflicts = intersection.conflicts
    for (a, b), zone in conflicts.items():
        assert (b, a) in conflicts
        assert conflicts[(b, a)] == zone.swapped()
        assert zone.a == a and zone.b == b
        assert zone.a_in_s <= zone.a_out_s and zone.b_in_s <= zone.b_out_s
    sn, ns, we = (0, 2), (2, 0), (3, 1)
    assert intersection.conflict(sn, we).kind == "cross"
    assert intersection.conflict(sn, ns) is None and intersection.conflict(ns, sn) is None
    for d in range(4):
        into = [k for k in intersection.movements if k[1] == d]
        assert len(into) == 3
        for a in into:
            for b in into:
                if a != b:
                    assert intersection.conflict(a, b).kind == "merge", (a, b)
    assert len(conflicts) // 2 == 28


def test_sumo_detects_junction_collisions_on_the_bundled_net(intersection):
    assert junction_collisions(intersection, (0, 2), (3, 1))
    # control: opposite straight movements never touch
    assert not junction_collisions(intersection, (0, 2), (2, 0))


# --------------------------------------------------------------------------- bring your own net
def test_example_sources_build_the_committed_example(tmp_path):
    for ext in ("nod", "edg"):
        shutil.copy(EXAMPLES / f"tls_two_lane.{ext}.xml", tmp_path)
    subprocess.run([sumo_binary("netconvert"), "-n", "tls_two_lane.nod.xml", "-e", "tls_two_lane.edg.xml",
                    "-o", "tls_two_lane.net.xml", *NETCONVERT_FLAGS], cwd=tmp_path, check=True,
                   capture_output=True)
    from mtp_sumo.network.build import _normalise_header

    _normalise_header(tmp_path / "tls_two_lane.net.xml", "tls_two_lane.net.xml")
    assert (tmp_path / "tls_two_lane.net.xml").read_bytes() == EXAMPLE_NET.read_bytes()


def test_example_net_is_signalised_with_two_lanes():
    net = sumolib.net.readNet(str(EXAMPLE_NET), withInternal=True, withPrograms=True)
    node = net.getNode("J")
    assert node.getType() == "traffic_light"
    assert has_tls(EXAMPLE_NET, "J")
    assert node.getCoord()[:2] == pytest.approx((500.0, 300.0))
    arms = [e for e in node.getIncoming() + node.getOutgoing() if e.getFunction() == ""]
    assert len(arms) == 8 and {e.getLaneNumber() for e in arms} == {2}
    assert {c.getState() for c in junction_connections(net, "J")} != {"M"}


def test_derived_example_has_no_lights_and_passes_everywhere(example_net, tmp_path, monkeypatch):
    monkeypatch.setenv("MTP_SUMO_CACHE", str(tmp_path / "cache"))
    derived = derive_unsignalised(example_net, "J")
    assert derived.parent == tmp_path / "cache" / "networks"  # the user's cache, never beside the net
    assert derived.name.startswith("tls_two_lane.J.") and derived.name.endswith(".net.xml")
    net = sumolib.net.readNet(str(derived), withInternal=True, withPrograms=True)
    assert net.getNode("J").getType() == "right_before_left"
    assert not has_tls(derived, "J") and not net.getTrafficLights()
    assert b"<tlLogic" not in derived.read_bytes()
    conns = junction_connections(net, "J")
    assert len(conns) == 16  # right, 2x straight, left from each arm
    assert {c.getState() for c in conns} == {"M"}
    # lane changes are forbidden on the arms and through the junction (cars stay on their paths)
    text = derived.read_text()
    for edge in ("S2J", "J2S", "E2J", "J2E", "N2J", "J2N", "W2J", "J2W", ":J_5"):
        for i in (0, 1):
            line = next(ln for ln in text.splitlines() if f'<lane id="{edge}_{i}"' in ln)
            assert 'changeLeft="emergency"' in line and 'changeRight="emergency"' in line, line


def test_derived_copy_is_cached_stable_and_byte_identical(example_net, tmp_path):
    a = derive_unsignalised(example_net, "J", tmp_path / "cache_a")
    b = derive_unsignalised(example_net, "J", tmp_path / "cache_b")
    assert a.name == b.name
    assert a.read_bytes() == b.read_bytes()
    assert b"generated on" not in a.read_bytes()
    mtime = a.stat().st_mtime_ns
    assert derive_unsignalised(example_net, "J", tmp_path / "cache_a") == a  # reused
    assert a.stat().st_mtime_ns == mtime
    # and the name does not depend on where the input lives
    other = tmp_path / "elsewhere"
    other.mkdir()
    assert derive_unsignalised(Path(shutil.copy(example_net, other)), "J").name == a.name


def test_example_intersection_geometry(example_net):
    inter = resolve_intersection(example_net, "J")
    assert inter.junction_id == "J" and inter.centre == pytest.approx((500.0, 300.0))
    assert [a.name for a in inter.arms] == ["south", "east", "north", "west"]
    assert [a.in_edge for a in inter.arms] == ["S2J", "E2J", "N2J", "W2J"]
    assert [a.out_edge for a in inter.arms] == ["J2S", "J2E", "J2N", "J2W"]
    assert [math.degrees(a.angle_rad) for a in inter.arms] == pytest.approx([-70, 20, 110, -160], abs=0.5)
    assert len(inter.movements) == 12
    net = sumolib.net.readNet(str(inter.net_file), withInternal=True)
    for key, m in inter.movements.items():
        assert m.turn == EXPECTED_TURNS[key], key
        assert turn_by_geometry(m) == m.turn, key
        _check_path(net, m)
        # lane choice: right turns and straight on the kerb lane, left turns from the inner lane
        expected_lane = "1" if m.turn == "left" else "0"
        assert m.lanes[0].endswith("_" + expected_lane) and m.lanes[-1].endswith("_" + expected_lane), m.lanes
    # two lanes each way: opposite straights are far apart, crossing straights conflict
    assert inter.conflict((0, 2), (2, 0)) is None
    assert inter.conflict((0, 2), (3, 1)).kind == "cross"
    assert inter.conflict((0, 2), (1, 2)).kind == "merge"  # east->north right turn joins lane 0
    for (a, b), zone in inter.conflicts.items():
        assert inter.conflicts[(b, a)] == zone.swapped()
    sn = inter.movement("south", "north")
    assert sn.s_at_distance_before_centre(50.0) == pytest.approx(sn.centre_s - 50.0, abs=0.5)
    with pytest.raises(GeometryError, match="exceeds the approach"):
        sn.s_at_distance_before_centre(150.0)


def test_internal_junction_chains_are_followed_on_the_signalised_original():
    """Left turns in the signalised original wait at an internal junction: :J_7_0 then :J_17_0."""
    inter = load_intersection(EXAMPLE_NET, "J")
    net = sumolib.net.readNet(str(EXAMPLE_NET), withInternal=True)
    left = inter.movement("south", "west")
    assert left.lanes == ("S2J_1", ":J_7_0", ":J_17_0", "J2W_1")
    for m in inter.movements.values():
        _check_path(net, m, internal_lanes=2 if m.turn == "left" else 1)


def test_sumo_detects_junction_collisions_on_the_derived_example(example_net):
    inter = resolve_intersection(example_net, "J")
    assert junction_collisions(inter, (0, 2), (3, 1))  # crossing straights
    assert junction_collisions(inter, (0, 3), (2, 0))  # left turn across the oncoming straight
    assert not junction_collisions(inter, (0, 2), (2, 0))


def test_netgenerate_grid_with_traffic_lights(grid_net):
    assert has_tls(grid_net, "B1")
    inter = resolve_intersection(grid_net, "B1")
    assert inter.net_file != grid_net and not has_tls(inter.net_file, "B1")
    net = sumolib.net.readNet(str(inter.net_file), withInternal=True)
    assert net.getNode("B1").getType() == "right_before_left"
    assert {c.getState() for c in junction_connections(net, "B1")} == {"M"}
    assert [(a.name, a.in_edge, a.out_edge) for a in inter.arms] == [
        ("south", "B0B1", "B1B0"), ("east", "C1B1", "B1C1"), ("north", "B2B1", "B1B2"), ("west", "A1B1", "B1A1")]
    assert len(inter.movements) == 12
    for key, m in inter.movements.items():
        assert m.turn == EXPECTED_TURNS[key]
        _check_path(net, m)
    # the rest of the grid keeps its lights
    assert has_tls(inter.net_file, "C1")
    assert junction_collisions(inter, (0, 2), (3, 1))


def test_arm_closest_to_south_comes_first(tmp_path):
    # rotated 40 deg clockwise: arm A points to -130 deg, B to -40 deg; A is closer to due south
    inter = resolve_intersection(write_cross(tmp_path / "rot", rotation_deg=-40.0), "X")
    assert [a.in_edge for a in inter.arms] == ["A2X", "B2X", "C2X", "D2X"]
    assert inter.movement("south", "north").turn == "straight"
    # rotated 40 deg counterclockwise: A at -50 deg is the closest
    inter = resolve_intersection(write_cross(tmp_path / "rot2", rotation_deg=40.0), "X")
    assert [a.in_edge for a in inter.arms] == ["A2X", "B2X", "C2X", "D2X"]


def test_unsignalised_priority_junction_is_derived_too(tmp_path):
    net_file = write_cross(tmp_path / "prio", node_type="priority")
    derived = derive_unsignalised(net_file, "X")
    assert derived != net_file
    net = sumolib.net.readNet(str(derived), withInternal=True)
    assert net.getNode("X").getType() == "right_before_left"
    assert {c.getState() for c in junction_connections(net, "X")} == {"M"}


def test_left_hand_net_picks_lanes_by_geometry(tmp_path):
    shutil.copy(EXAMPLES / "tls_two_lane.nod.xml", tmp_path)
    shutil.copy(EXAMPLES / "tls_two_lane.edg.xml", tmp_path)
    subprocess.run([sumo_binary("netconvert"), "-n", "tls_two_lane.nod.xml", "-e", "tls_two_lane.edg.xml",
                    "-o", "lh.net.xml",
                    "--lefthand", "true", *NETCONVERT_FLAGS], cwd=tmp_path, check=True, capture_output=True)
    inter = resolve_intersection(tmp_path / "lh.net.xml", "J")
    assert len(inter.movements) == 12
    for key, m in inter.movements.items():
        assert m.turn == EXPECTED_TURNS[key]  # geometric names do not depend on the driving side
        # in left-hand traffic the kerb-side turn is left: left turns and straight use lane 0
        assert m.lanes[0].endswith("_1" if m.turn == "right" else "_0"), m.lanes


def test_unknown_junction_is_a_geometry_error_naming_it(example_net):
    with pytest.raises(GeometryError, match="'NOPE'"):
        resolve_intersection(example_net, "NOPE")
    with pytest.raises(GeometryError, match="'NOPE'"):
        load_intersection(example_net, "NOPE")


def test_t_junctions_take_the_slots_nearest_their_arms_and_other_arm_counts_are_rejected(grid_net):
    """The grid's edge nodes are T junctions, each missing the slot its missing road would take; a corner
    (two arms, a bend) is an error naming the junction."""
    expected = {"A1": ("south", "east", "north"), "B0": ("east", "north", "west"),
                "B2": ("south", "east", "west"), "C1": ("south", "north", "west")}
    for junction, names in expected.items():
        inter = resolve_intersection(grid_net, junction)
        assert tuple(a.name for a in inter.arms) == names, junction
        assert len(inter.movements) == 6 and inter.frame_rotation_rad == 0.0
        for arm in inter.arms:
            assert abs(math.degrees(arm.angle_rad) - (-90 + 90 * arm.index) + 180) % 360 - 180 == pytest.approx(
                0.0, abs=1.0)
    inter = resolve_intersection(grid_net, "B2")  # no north arm
    with pytest.raises(GeometryError, match=r"junction B2 has no north arm \(its arms: south, east, west\)"):
        inter.movement("south", "north")
    assert inter.movement("south", "west").turn == "left" and inter.movement("east", "west").turn == "straight"
    with pytest.raises(GeometryError, match="need three or four arms") as err:
        resolve_intersection(grid_net, "A0")  # a corner: two arms
    assert "'A0'" in str(err.value)


def test_a_junction_with_two_arms_is_one_line_exit_2(grid_net, run_cli):
    out = run_cli("network", "info", str(grid_net), "--junction", "A0")
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert "need three or four arms" in out.stderr


def test_network_info_without_a_junction_points_to_the_survey(grid_net, run_cli):
    """``network info NET`` takes the bundled net's junction C by default: on a net without one, the one
    error line names the command that lists the net's usable junctions, as typed; one of them then works."""
    shutil.copy(grid_net, grid_net.parent / "my grid.net.xml")
    for net in (grid_net, grid_net.parent / "my grid.net.xml"):
        out = run_cli("network", "info", net.name, cwd=net.parent)
        assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
        assert out.stderr.strip() == (f"mtp-sumo: error: junction 'C' not found in {net.name}; "
                                      f"`mtp-sumo network junctions {shlex.quote(net.name)}` lists the usable ones")
        listed = run_cli("network", "junctions", net.name, cwd=net.parent)
        first = listed.stdout.splitlines()[2].split()[-1]
        assert run_cli("network", "info", net.name, "--junction", first, cwd=net.parent).returncode == 0


def test_stock_scenario_on_a_t_junction_names_the_missing_arm_and_a_t_scenario_runs(tmp_path, run_cli):
    """A T (no north arm): the stock two-agent scenario (the ego bound north, the other car from the north)
    is one line on ego.destination, then on agents.0.arm, exit 2; turned into a T scenario (ego south -> west, the other east -> west) it
    runs with autopilot and MTPnav, whose modes toward the missing arm are dropped."""
    import pandas as pd

    folder = tmp_path / "t"
    nodes = ['<node id="X" x="0" y="0" type="priority"/>', '<node id="A" x="0" y="-100" type="dead_end"/>',
             '<node id="B" x="100" y="0" type="dead_end"/>', '<node id="D" x="-100" y="0" type="dead_end"/>']
    edges = [f'<edge id="{u}2{v}" from="{u}" to="{v}" numLanes="1" speed="13.89"/>'
             for a in "ABD" for u, v in ((a, "X"), ("X", a))]
    net_file = netconvert_nodes_edges(folder, nodes, edges, name="t")
    text = (REPO / "scenarios" / "two_agent_hard.yaml").read_text()
    text = text.replace("net_file: null", f"net_file: {net_file}").replace("junction: C", "junction: X")
    text_ego_west = text.replace("  destination: north\n", "  destination: west\n", 1)
    for name, body, field in (("stock", text, "ego.destination"), ("ego_west", text_ego_west, "agents.0.arm")):
        (tmp_path / f"{name}.yaml").write_text(body)
        out = run_cli("run", f"{name}.yaml", "--trials", "1", "--quiet", "--out", name)
        assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
        assert f"error: {field}: junction X has no north arm (its arms: south, east, west)" in out.stderr
    text = text_ego_west
    text = text.replace("  - arm: north ", "  - arm: east ").replace("    destination: east\n", "    destination: west\n")
    (tmp_path / "t.yaml").write_text(text)
    for controller in ("autopilot", "mtpnav"):
        out = run_cli("run", "t.yaml", "--trials", "2", "--controller", controller, "--quiet", "--out", controller)
        assert out.returncode == 0, out.stderr
        results = pd.read_csv(tmp_path / controller / "results.csv")
        assert len(results) == 2 and results["error"].isna().all(), results["error"].tolist()


def test_junction_survey_of_a_grid_lists_the_centre_and_the_t_junctions_as_usable(grid_net):
    from mtp_sumo.network.junctions import survey_junctions

    found = {j.junction_id: j for j in survey_junctions(grid_net)}
    # the corners have two arms (a bend in the road): left out; the four edge nodes are T junctions
    assert set(found) == {"B1", "A1", "B0", "B2", "C1"}
    centre = found["B1"]
    assert centre.usable and centre.type == "traffic_light" and centre.one_way == 0
    assert [(a.in_edge, a.out_edge) for a in centre.arms] == [("B0B1", "B1B0"), ("C1B1", "B1C1"),
                                                              ("B2B1", "B1B2"), ("A1B1", "B1A1")]
    assert all((a.lanes_in, a.lanes_out) == (2, 2) for a in centre.arms)
    assert all(120.0 < a.approach_m < 150.0 for a in centre.arms)  # 150 m apart, less the junctions
    for t in ("A1", "B0", "B2", "C1"):  # T junctions: usable too
        assert found[t].usable and found[t].problem is None and len(found[t].arms) == 3
    assert resolve_intersection(grid_net, "B1").junction_id == "B1"


def test_network_junctions_cli_lists_usable_filters_and_reports_bad_input(grid_net, tmp_path, run_cli):
    out = run_cli("network", "junctions", str(grid_net))
    assert out.returncode == 0, out.stderr
    rows = [line.split() for line in out.stdout.splitlines()[2:]]
    assert [r[-1] for r in rows] == ["A1", "B0", "B1", "B2", "C1"] and all(r[-2] == "usable" for r in rows)
    out = run_cli("network", "junctions", str(grid_net), "--all")
    assert out.returncode == 0 and len(out.stdout.splitlines()) == 2 + 5
    out = run_cli("network", "junctions", str(grid_net), "--min-approach-m", "500")
    assert out.returncode == 0 and len(out.stdout.splitlines()) == 2  # header lines only
    (tmp_path / "broken.net.xml").write_text("<net")
    for bad in ("broken.net.xml", "missing.net.xml"):
        out = run_cli("network", "junctions", bad)
        assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
        assert out.stderr.startswith("mtp-sumo: error:")


def _sumo_net(*parts: str) -> Path:
    """A net that ships with eclipse-sumo, under its SUMO_HOME."""
    import sumo

    return Path(sumo.SUMO_HOME, *parts)


def test_junction_survey_names_the_arms_as_the_geometry_and_the_scenarios_do(run_cli):
    """On Braunschweig's OSM net every usable junction's arms come named and ordered as ``network info``
    (the geometry) has them, the edges too; cluster_26153656_34673725's south arm points at -91 deg (it
    sorted last counterclockwise from due south) and leads; the table leads each arm's figures with its
    initial."""
    from mtp_sumo.network.junctions import survey_junctions

    net = _sumo_net("tools", "game", "bs3d", "bs.net.xml")
    usable = [j for j in survey_junctions(net) if j.usable]
    assert len(usable) >= 10
    for j in usable:
        arms = load_intersection(net, j.junction_id).arms
        assert [(a.name, a.in_edge, a.out_edge) for a in j.arms] == [(a.name, a.in_edge, a.out_edge) for a in arms]
    skewed = next(j for j in usable if j.junction_id == "cluster_26153656_34673725")
    assert [a.name for a in skewed.arms] == ["south", "east", "north", "west"]
    assert -92.0 < skewed.arms[0].angle_deg < -90.0
    out = run_cli("network", "junctions", str(net))
    assert out.returncode == 0, out.stderr
    row = next(line.split() for line in out.stdout.splitlines() if line.endswith(" cluster_26153656_34673725"))
    assert row[2:6] == ["S1/1", "E2/2", "N1/1", "W2/2"] and [t[0] for t in row[6:10]] == ["S", "E", "N", "W"]
    assert "S E N W" in out.stdout.splitlines()[0]


def test_a_traffic_light_with_several_programs_is_derived_and_runs(tmp_path, run_cli):
    """Braunschweig's one signalised junction: its light has programs 0 to 3, and netconvert 1.28 crashed
    (exit 245) turning it into right_before_left; with only program 0 in netconvert's input it converts,
    with no light left, and the stock Hard scenario runs there."""
    import pandas as pd

    net = _sumo_net("tools", "game", "bs3d", "bs.net.xml")
    junction = "cluster_104171179_28142770_28298581_28298587"
    original = sumolib.net.readNet(str(net), withPrograms=True)
    assert sorted(original.getTLS(junction).getPrograms()) == ["0", "1", "2", "3"]
    derived = derive_unsignalised(net, junction, cache_dir=tmp_path / "cache")
    assert not has_tls(derived, junction) and "<tlLogic" not in derived.read_text()
    out_net = sumolib.net.readNet(str(derived), withInternal=True)
    assert out_net.getNode(junction).getType() == "right_before_left"
    assert {c.getState() for c in junction_connections(out_net, junction)} == {"M"}
    text = (REPO / "scenarios" / "real" / "bs_residential.yaml").read_text()
    assert '  junction: "34814866"\n' in text
    (tmp_path / "signalised.yaml").write_text(text.replace('  junction: "34814866"\n', f'  junction: "{junction}"\n'))
    out = run_cli("run", "signalised.yaml", "--trials", "2", "--controller", "autopilot", "--quiet", "--out", "out",
                  timeout=600)
    assert out.returncode == 0, out.stderr
    results = pd.read_csv(tmp_path / "out" / "results.csv")
    assert len(results) == 2 and results["error"].isna().all()


def test_junction_with_pedestrian_crossings_is_derived_without_them(tmp_path):
    """OSM-style nets have sidewalks, crossings and walking areas at the junction: the connection patch
    names road connections only (netconvert refuses crossing edges), and the crossings are discarded (a
    turning car yields to a crossing whatever its connection says)."""
    net_file = write_cross(tmp_path / "peds", node_type="priority",
                           extra=["--sidewalks.guess", "true", "--crossings.guess", "true"])
    original = sumolib.net.readNet(str(net_file), withInternal=True)
    assert any(e.getFunction() == "crossing" for e in original.getEdges(withInternal=True))
    inter = resolve_intersection(net_file, "X")
    net = sumolib.net.readNet(str(inter.net_file), withInternal=True)
    assert not any(e.getFunction() == "crossing" for e in net.getEdges(withInternal=True))
    assert {c.getState() for c in junction_connections(net, "X")} == {"M"}
    assert len(inter.movements) == 12  # the sidewalk lanes are not taken for the cars' paths
    assert all(not m.lanes[0].endswith("_0") for m in inter.movements.values())  # lane 0 is the sidewalk
    assert junction_collisions(inter, (0, 2), (3, 1))


def test_netconvert_failures_name_their_first_error_line():
    from mtp_sumo.network.build import first_error_line

    output = ("Warning: something harmless\n"
              "Error: The connection-source edge ':J_c0' is not known.\n"
              "Error: The connection-source edge ':J_w1' is not known.\n"
              "Quitting (on error).\n")
    assert first_error_line(output) == "The connection-source edge ':J_c0' is not known. (and 1 more errors)"
    assert first_error_line("Quitting (on error).\n") == "Quitting (on error)."
    assert first_error_line("") is None


def test_netconvert_error_reaches_the_user_as_its_first_line(tmp_path):
    (tmp_path / "bad.nod.xml").write_text('<nodes><node id="a" x="0" y="0"/></nodes>\n')
    (tmp_path / "bad.edg.xml").write_text('<edges><edge id="e" from="a" to="nowhere"/></edges>\n')
    from mtp_sumo.network.build import _run_netconvert

    with pytest.raises(NetworkError) as err:
        _run_netconvert(["-n", "bad.nod.xml", "-e", "bad.edg.xml", "-o", "bad.net.xml"], cwd=tmp_path)
    message = str(err.value)
    assert message.startswith("netconvert failed: ") and "Quitting" not in message and "nowhere" in message


def test_target_speeds_above_the_lane_speed_limit_are_capped_and_recorded(tmp_path, run_cli):
    """A residential net's 30 km/h limit is below many drawn target speeds; SUMO refuses a departure
    faster than the lane, so without the cap every such trial would end in a SUMO error."""
    import pandas as pd

    net_file = write_cross(tmp_path / "slow", arm_m=120.0, speed_mps=8.33)
    inter = resolve_intersection(net_file, "X")
    assert all(abs(m.speed_limit_mps - 8.33) < 1e-6 for m in inter.movements.values())
    text = (REPO / "scenarios" / "three_agent_hard.yaml").read_text()
    text = text.replace("net_file: null", f"net_file: {net_file}").replace("junction: C", "junction: X")
    scenario_file = tmp_path / "slow.yaml"
    scenario_file.write_text(text)
    out = run_cli("run", str(scenario_file), "--trials", "3", "--controller", "autopilot",
                  "--out", str(tmp_path / "out"))
    assert out.returncode == 0, out.stderr
    results = pd.read_csv(tmp_path / "out" / "results.csv")
    assert results["error"].isna().all()
    vehicles = pd.read_csv(tmp_path / "out" / "vehicles.csv")
    assert len(vehicles) == 3 * 3 and (vehicles["target_speed_mps"] <= 8.33 + 1e-9).all()
    capped = vehicles[vehicles["drawn_target_speed_mps"].notna()]
    assert len(capped) > 0 and (capped["drawn_target_speed_mps"] > 8.33).all()
    assert (capped["target_speed_mps"] - 8.33).abs().max() < 1e-4
    assert "target speeds capped at the lanes' speed limit" in out.stdout
    speeds = pd.read_parquet(tmp_path / "out" / "trajectories.parquet")["speed_mps"]
    assert speeds.max() <= 8.33 * 1.01  # SUMO's own speed factor is 1 for the harness's vTypes


def test_roads_split_into_short_edges_are_followed_up_and_downstream(tmp_path):
    """Only 30 m of each arm touches the junction (less its and the next node's internal lengths); the path
    follows the road through the node where a side road joins (the straightest continuation, not the side
    road) to 115 m, both ways."""
    inter = resolve_intersection(write_split_cross(tmp_path / "split", near_m=30.0), "X")
    sn = inter.movement("south", "north")
    assert sn.edges == ("A2Ai", "Ai2X", "X2Ci", "Ci2C")
    assert sn.route_lanes == ("A2Ai_0", "Ai2X_0", "X2Ci_0", "Ci2C_0")
    assert sn.approach_lane == "Ai2X_0" and sn.exit_lane == "X2Ci_0"
    assert all(lane.startswith(":X_") for lane in sn.junction_lanes) and sn.junction_lanes
    assert sn.exit_lanes[0] == "X2Ci_0" and sn.exit_lanes[-1] == "Ci2C_0"
    assert any(lane.startswith(":Ai_") for lane in sn.lanes)  # the node passed upstream is on the path
    assert sn.stop_line_s > 100.0 and sn.length_m - sn.exit_s > 100.0
    assert np.linalg.norm(sn.position(0.0)) > 110.0
    # a start 60 m out lies on the far edge, on the route that begins there; 12 m out on the approach edge
    start = sn.s_at_distance_before_centre(60.0)
    assert sn.departure(start)[:2] == (0, "A2Ai_0") and sn.departure(start)[3] == pytest.approx(start)
    k, lane, pos, s = sn.departure(sn.s_at_distance_before_centre(12.0))
    assert (k, lane) == (1, "Ai2X_0") and s == pytest.approx(sn.s_at_distance_before_centre(12.0))
    assert pos == pytest.approx(s - sn.lane_offsets_m["Ai2X_0"])
    # 30 m out is inside node Ai, where SUMO cannot insert a car: it departs at the start of the edge after
    inside = sn.s_at_distance_before_centre(30.0)
    k, lane, pos, s = sn.departure(inside)
    before = sn.lanes[sn.lanes.index("Ai2X_0") - 1]
    assert before.startswith(":Ai_") and (k, lane, pos) == (1, "Ai2X_0", 0.0)
    assert s == sn.lane_offsets_m["Ai2X_0"] and inside < s < inside + 15.0
    # the departure speed: the target, unless a slow lane ahead is too close to brake for (20% margin)
    node_lane = before
    slow = dataclasses.replace(sn, lane_speeds_mps={**sn.lane_speeds_mps, node_lane: 5.0})
    at = sn.lane_offsets_m[node_lane] - 10.0
    assert slow.departure_speed_mps(at, 12.0, 4.5, 0.1) == pytest.approx(math.sqrt(25.0 + 2 * 0.8 * 4.5 * 10.0))
    assert slow.departure_speed_mps(at - 60.0, 12.0, 4.5, 0.1) == 12.0 and sn.departure_speed_mps(at, 12.0, 4.5, 0.1) == 12.0
    # less than one step (at its limit) before the slow lane: that limit, as SUMO checks it there
    assert slow.departure_speed_mps(sn.lane_offsets_m[node_lane] - 0.49, 12.0, 4.5, 0.1) == 5.0
    # every movement is continuous and all twelve exist
    net = sumolib.net.readNet(str(inter.net_file), withInternal=True)
    assert len(inter.movements) == 12
    for m in inter.movements.values():
        assert np.all(np.diff(m.s) > 0)
        for a, b in zip(m.lanes, m.lanes[1:]):
            assert math.dist(net.getLane(a).getShape()[-1][:2], net.getLane(b).getShape()[0][:2]) < 0.5, (a, b)


def test_a_road_that_ends_short_is_an_error_naming_the_length_and_the_reason(tmp_path, run_cli):
    """Traffic lights at the node 15 m up the south arm: the cars would stop there, so the path ends. The
    stock scenario on it is one line on ego.start_distance_m, exit 2."""
    net_file = write_split_cross(tmp_path / "tls", tls_arm="A")
    text = (REPO / "scenarios" / "three_agent_hard.yaml").read_text()
    (tmp_path / "short.yaml").write_text(text.replace("net_file: null", f"net_file: {net_file}")
                                         .replace("junction: C", "junction: X"))
    out = run_cli("run", "short.yaml", "--trials", "1", "--quiet", "--out", "out")
    assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
    assert "ego.start_distance_m" in out.stderr and "traffic lights at junction Ai" in out.stderr
    inter = resolve_intersection(net_file, "X")
    sn = inter.movement("south", "north")
    assert sn.edges[0] == "Ai2X" and "traffic lights at junction Ai" in sn.approach_end
    with pytest.raises(GeometryError, match=r"exceeds the approach length \(\d+\.\d m from the centre; "
                                            r"traffic lights at junction Ai\)"):
        sn.s_at_distance_before_centre(45.0)
    # the north arm's road runs on to its dead end 115 m out, past its own side road
    ns = inter.movement("north", "south")
    assert ns.edges == ("C2Ci", "Ci2X", "X2Ai") and "traffic lights at junction Ai" in ns.exit_end


def test_stock_scenario_runs_on_roads_split_into_short_edges(tmp_path, run_cli):
    """The stock three-agent Hard scenario (starts 30-60 m out, beyond the 15 m arm edges): no trial
    errors, and each car's recorded position lies on its movement's path through the upstream node."""
    import pandas as pd

    net_file = write_split_cross(tmp_path / "split")
    text = (REPO / "scenarios" / "three_agent_hard.yaml").read_text()
    text = text.replace("net_file: null", f"net_file: {net_file}").replace("junction: C", "junction: X")
    scenario_file = tmp_path / "split.yaml"
    scenario_file.write_text(text)
    for controller in ("autopilot", "mtpnav"):
        out = run_cli("run", str(scenario_file), "--trials", "2", "--controller", controller, "--quiet",
                      "--out", str(tmp_path / controller))
        assert out.returncode == 0, out.stderr
        results = pd.read_csv(tmp_path / controller / "results.csv")
        assert len(results) == 2 and results["error"].isna().all(), results["error"].tolist()
    inter = resolve_intersection(net_file, "X")
    traj = pd.read_parquet(tmp_path / "autopilot" / "trajectories.parquet")
    ego = traj[(traj["trial"] == 0) & (traj["vehicle_id"] == "ego")]
    path = inter.movement("south", "north")
    xy = ego[["x_m", "y_m"]].to_numpy()
    off_path = np.linalg.norm(path.position(path.project(xy)) - xy, axis=1)
    assert len(xy) > 20 and off_path.max() < 0.3
    assert np.linalg.norm(xy[0]) > 40.0  # it started beyond the 15 m edge


@pytest.mark.slow
def test_fit_to_my_junction_generate_train_and_run_with_the_checkpoint(tmp_path, run_cli):
    """The README's path from a user's net to a checkpoint trained on it, on a small net unlike the bundled
    cross (off-centre, turned 20 degrees, roads split into short edges, 30 km/h): generate a dataset on the
    junction, train MTP on it, run MTPnav with ``ego.mtpnav.checkpoint``. Grid speeds above the limit are
    capped as driven, and the data is recorded in the intersection frame (centre at the origin, the south
    arm along -y), the frame MTPnav then asks the model in."""
    import pandas as pd
    import yaml

    from mtp_sumo.data.store import open_dataset

    net_file = write_split_cross(tmp_path / "mine", near_m=30.0, centre=(500.0, 300.0), rotation_deg=20.0,
                                 speed_mps=8.33, bend_deg=0.0)
    dataset = {
        "name": "mine", "network": {"net_file": str(net_file), "junction": "X"}, "n_agents": 2, "seed": 5,
        "target_speeds_mps": [5.6, 11.2], "accels_mps2": [1.0, 4.0], "start_distance_m": [35, 65],
        "end_distance_m": 30, "time_limit_s": 60, "shard_size": 20, "drivers": {"regime": "decentralized"}}
    (tmp_path / "mine.yaml").write_text(yaml.safe_dump(dataset, sort_keys=False))
    out = run_cli("generate", "mine.yaml", "--out", "data", "--workers", "1", "--limit", "40", "--quiet",
                  timeout=600)
    assert out.returncode == 0, out.stderr
    manifest = json.loads((tmp_path / "data" / "manifest.json").read_text())
    assert manifest["failed"]["count"] == 0, manifest["failed"]
    assert manifest["episodes"] > 30
    rows = open_dataset(tmp_path / "data").read()
    assert rows["target_speed_mps"].max() <= 8.33 + 1e-4 and rows["speed_mps"].max() <= 8.33 * 1.01
    assert (rows["target_speed_mps"] < 6.0).any()  # the 5.6 m/s speed is kept as it is
    first = rows[(rows["step"] == 0) & (rows["origin"] == 0)]
    # on the south arm, turned to point along -y: x is the lane's offset from the road's centreline (starts
    # 35-65 m out; one inside node Ai, 30 m out, departs where the edge after it begins, about 22 m out)
    assert len(first) and first["x_m"].abs().max() < 2.5 and (first["y_m"] < -20.0).all()

    out = run_cli("train", "--data", "data", "--model", "mtp", "--out", "mine.pt", "--steps", "4",
                  "--batch-size", "8", "--eval-every", "2", "--val-windows", "16", "--quiet", timeout=600)
    assert out.returncode == 0, out.stderr
    text = (REPO / "scenarios" / "two_agent_hard.yaml").read_text()
    text = text.replace("net_file: null", f"net_file: {net_file}").replace("junction: C", "junction: X")
    text = text.replace("  arrival_distance_m: 40\n", f"  arrival_distance_m: 40\n  mtpnav:\n"
                                                       f"    checkpoint: {tmp_path / 'mine.pt'}\n")
    (tmp_path / "mine_run.yaml").write_text(text)
    out = run_cli("run", "mine_run.yaml", "--trials", "2", "--controller", "mtpnav", "--quiet", "--out", "run",
                  timeout=600)
    assert out.returncode == 0, out.stderr
    results = pd.read_csv(tmp_path / "run" / "results.csv")
    assert len(results) == 2 and results["error"].isna().all()


def test_sumo_home_prefix_names_a_net_that_ships_with_sumo(monkeypatch, tmp_path):
    import sumo

    from mtp_sumo.config import ConfigError, load_scenario

    # importing libsumo may point SUMO_HOME at the sumo_data package, which has no tools/: eclipse-sumo's
    # own folder comes first
    monkeypatch.setenv("SUMO_HOME", str(tmp_path))
    scenario = load_scenario(REPO / "scenarios" / "real" / "drt_priority_a.yaml")
    assert scenario.network.net_file == Path(sumo.SUMO_HOME) / "tools" / "game" / "DRT" / "osm.net.xml"
    assert scenario.network.net_file.is_file()
    bad = tmp_path / "bad.yaml"
    bad.write_text((REPO / "scenarios" / "real" / "drt_priority_a.yaml").read_text().replace(
        "tools/game/DRT/osm.net.xml", "tools/game/nowhere.net.xml"))
    with pytest.raises(ConfigError, match=r"network.net_file: file not found: \$SUMO_HOME/tools/game/nowhere"):
        load_scenario(bad)


@pytest.mark.parametrize("name", ["drt_priority_a", "bs_residential"])
def test_real_osm_junctions_run_the_stock_hard_scenario(name, tmp_path, run_cli):
    """Two of the real junctions of scenarios/real/ (OSM-derived nets that ship with SUMO: one with
    sidewalks and pedestrian crossings, two lanes each way; one residential 30 km/h junction): the
    stock three-agent Hard scenario with only the net and junction changed runs without a trial error."""
    import pandas as pd

    out = run_cli("run", str(REPO / "scenarios" / "real" / f"{name}.yaml"), "--trials", "2", "--controller",
                  "autopilot", "--quiet", "--out", str(tmp_path / "out"), timeout=600)
    assert out.returncode == 0, out.stderr
    results = pd.read_csv(tmp_path / "out" / "results.csv")
    assert len(results) == 2 and results["error"].isna().all()


def test_a_real_t_junction_runs_mtpnav_in_the_closed_loop(tmp_path, run_cli):
    """scenarios/real/drt_t_junction.yaml (an OSM T junction: south, north and west arms): MTPnav drives the
    ego's left turn into the stem with the bundled predictor (modes toward the missing arm dropped)."""
    import pandas as pd

    from mtp_sumo.config import load_scenario
    from mtp_sumo.network import resolve_intersection

    scenario = load_scenario(REPO / "scenarios" / "real" / "drt_t_junction.yaml")
    arms = resolve_intersection(scenario.network.net_file, scenario.network.junction).arms
    assert [a.name for a in arms] == ["south", "north", "west"]
    out = run_cli("run", str(REPO / "scenarios" / "real" / "drt_t_junction.yaml"), "--trials", "2", "--controller",
                  "mtpnav", "--quiet", "--out", str(tmp_path / "out"), timeout=600)
    assert out.returncode == 0, out.stderr
    results = pd.read_csv(tmp_path / "out" / "results.csv")
    assert len(results) == 2 and results["error"].isna().all()
    assert results["takeover_time_s"].notna().all()  # MTPnav took the ego over in every trial


def test_a_departure_speed_rounded_past_the_cars_max_speed_still_departs():
    """Trial 18 (seed 2020) of the real T junction: agent0 starts 0.7 m before the end of a lane at its target
    speed, 10.7537 m/s. Written with three decimals, 10.754 m/s is above its vType's maxSpeed, and SUMO refused
    the insertion ("slow lane ahead": the next lane's limit for the car is that maxSpeed); the departure speed
    is now capped at the maxSpeed itself."""
    from mtp_sumo.config import load_scenario
    from mtp_sumo.network import resolve_intersection
    from mtp_sumo.sim.session import SumoSession
    from mtp_sumo.trial import sample_trial

    scenario = load_scenario(REPO / "scenarios" / "real" / "drt_t_junction.yaml")
    intersection = resolve_intersection(scenario.network.net_file, scenario.network.junction)
    spec = sample_trial(scenario, intersection, 18, 2020)
    agent0 = next(v for v in spec.vehicles if v.vehicle_id == "agent0")
    assert float(f"{agent0.params.target_speed_mps:.3f}") > agent0.params.target_speed_mps  # the case itself
    session = SumoSession(intersection, 0.1)
    try:
        session.reset(1)
        for vehicle in spec.vehicles:
            session.add_vehicle(vehicle)
        session.step()
        assert set(session.states()) == {"ego", "agent0", "agent1"}
        assert session.states()["agent0"].speed_mps <= agent0.params.target_speed_mps
    finally:
        session.close()


def test_a_start_less_than_a_step_before_a_slow_lane_departs_at_its_limit():
    """The OSM net of SUMO's DRT game (tools/game/DRT/osm.net.xml), junction 1560223464: south -> east
    turns on an internal lane limited to 6.61 m/s that starts right at the stop line. SUMO's insertion check asks a car less than one step of travel at
    that limit before it (0.66 m) for that limit itself, not for what braking allows, and refused every
    faster departure ("slow lane ahead"); 98 of 1876 starts just before slow lanes at this junction and
    1560223636 were refused. Starts 5 mm to 3 m before that lane, at two target speeds and two
    decelerations, now all depart, at most at the limit where closer than a step."""
    from mtp_sumo.config import load_scenario
    from mtp_sumo.network import resolve_intersection
    from mtp_sumo.sim.session import SumoSession
    from mtp_sumo.trial import sample_trial

    scenario = load_scenario(REPO / "scenarios" / "two_agent_hard.yaml")
    intersection = resolve_intersection(_sumo_net("tools", "game", "DRT", "osm.net.xml"), "1560223464")
    movement = intersection.movement("south", "east")
    slow = next(lane for lane in movement.junction_lanes if movement.lane_speeds_mps[lane] < 7.0)
    limit, start = movement.lane_speeds_mps[slow], movement.lane_offsets_m[slow]
    base = sample_trial(scenario, intersection, 0).vehicles[0]
    session = SumoSession(intersection, 0.1, profiles=scenario.all_profiles())
    try:
        for gap in (0.005, 0.2, 0.4, 0.6, 0.65, 1.0, 2.0, 3.0):
            for speed, decel in ((8.5, 2.5), (12.4, 4.5)):
                params = dataclasses.replace(base.params, target_speed_mps=speed, decel_mps2=decel)
                session.reset(1)
                session.add_vehicle(dataclasses.replace(base, vehicle_id="car", is_ego=False, movement=movement.key,
                                                        params=params, start_s=float(start - gap)))
                session.step()
                assert "car" in session.states(), (gap, speed, decel)
                if gap < limit * 0.1:
                    assert session.states()["car"].speed_mps <= limit
    finally:
        session.close()


def test_missing_net_file_is_reported(tmp_path):
    with pytest.raises(NetworkError, match="not found"):
        derive_unsignalised(tmp_path / "missing.net.xml", "J")


# --------------------------------------------------------------------------- the example scenario
def test_example_scenario_loads_and_runs(tmp_path, run_cli):
    from mtp_sumo.config import load_scenario

    (tmp_path / "scenarios" / "examples").mkdir(parents=True)
    (tmp_path / "networks" / "examples").mkdir(parents=True)
    scenario_file = Path(shutil.copy(REPO / "scenarios" / "examples" / "byo_tls_two_lane.yaml",
                                     tmp_path / "scenarios" / "examples"))
    shutil.copy(EXAMPLE_NET, tmp_path / "networks" / "examples")
    scenario = load_scenario(scenario_file)
    assert scenario.network.junction == "J"
    assert scenario.network.net_file == (tmp_path / "networks" / "examples" / EXAMPLE_NET.name).resolve()
    result = run_cli("run", str(scenario_file), "--trials", "2", "--controller", "autopilot",
                     "--out", str(tmp_path / "out"))
    assert result.returncode == 0, result.stderr
    assert "autopilot: 2 trials" in result.stdout
    assert (tmp_path / "out" / "results.csv").is_file()
