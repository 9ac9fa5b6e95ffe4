"""Intersection geometry from sumolib: centre, arms, movements (paths) and conflict zones.

Arm order (the order of the destination one-hot the model uses): the junction's
four two-way arms sorted counterclockwise by the direction in which they leave the
centre, starting from the arm closest to due south (-90 deg; on an exact tie, the
one counterclockwise of south). On the bundled net that is ``0 south, 1 east,
2 north, 3 west``; on a user's net the names are those of the same slots, whatever
the compass says (an arm pointing south-west at -130 deg is "south" if it is the
closest to -90 deg). An arm's direction is measured from the centre to the point
15 m back along its edges from the junction. A three-arm (T) junction takes three of the
four slots, in the same circular order, those closest to its arms' compass directions
(:func:`_t_junction_slots`); ``Intersection.arms`` then has three arms, the movements
between them only, and a scenario that names the missing arm is a one-line error. Other
arm counts are errors.

Only roads count as arms: normal edges that allow ``passenger`` (footpaths, rail,
crossings and walking areas are ignored). On an arm with several lanes a movement
uses one lane: right turns the rightmost approach lane, left turns the leftmost,
straight movements the kerb lane (index 0), as SUMO's connections allow.

All lengths are metres, angles radians (counterclockwise from +x) unless named
``*_deg``. A movement's path is the approach lane, the internal lane(s) and the
exit lane joined into one polyline parameterised by arc length ``s``.

Real maps split a road into many short edges (every OSM node where a side road joins, or where a
tag changes, ends an edge). A movement's path therefore follows its road upstream of the approach
edge and downstream of the exit edge, over as many edges as it takes to reach
:data:`APPROACH_REACH_M` before the stop line and :data:`EXIT_REACH_M` after the junction
(:func:`follow_road`): at each node it takes the road edge that continues straightest (within 45
degrees; never a U-turn), and it stops at a dead end, at a node with traffic lights (they would stop
the cars), or where no road continues. ``s = 0`` is then the start of the first followed edge, the
route (``Movement.edges``) is the whole chain of edges, and a start distance beyond the chain is an
error that names the length reached and why the road ends there. On the bundled cross and on nets
whose arm edges are long enough, nothing is followed and the paths are the single edges'.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import cached_property, lru_cache
from pathlib import Path

import numpy as np
from numba import njit

from mtp_sumo.errors import UserError

ARM_NAMES: tuple[str, ...] = ("south", "east", "north", "west")
#: Lateral distance (m) between two paths' centrelines under which cars on them can touch.
CONFLICT_DISTANCE_M = 2.6
#: Sampling step (m) used to find conflict zones.
_SAMPLE_M = 0.25
#: A movement's path follows its road upstream until it starts at least this far before the stop line (m)...
APPROACH_REACH_M = 120.0
#: ... and downstream until it ends at least this far after the junction's exit (m), where it can.
EXIT_REACH_M = 80.0
#: At a node the road continues along the edge that turns least, if by less than this.
ROAD_CONTINUES_RAD = math.radians(45)
_TLS_TYPES = ("traffic_light", "traffic_light_unregulated", "traffic_light_right_on_red")


class GeometryError(UserError, ValueError):
    """The junction does not have the shape the harness needs; the message is one line."""


class MissingArmError(GeometryError):
    """A T junction has no arm in the slot asked for (``slot``: 0 south, 1 east, 2 north, 3 west)."""

    def __init__(self, message: str, slot: int):
        super().__init__(message)
        self.slot = slot


def split_lane_id(lane_id: str) -> tuple[str, int]:
    """A SUMO lane id ``EDGE_INDEX`` -> ``(EDGE, INDEX)``."""
    edge, index = lane_id.rsplit("_", 1)
    return edge, int(index)


def _wrap_rad(angle):
    """An angle (rad; a number or an array) wrapped into [-pi, pi)."""
    return (angle + math.pi) % (2 * math.pi) - math.pi


def arm_index(name_or_index: str | int) -> int:
    if isinstance(name_or_index, int):
        return name_or_index
    return ARM_NAMES.index(name_or_index)


@njit(cache=True)
def _project_points(xy, a, d, seg_len2, seg_len, s):
    """:meth:`Movement.project` for points ``xy (P, 2)``: per point, the segment whose nearest point is
    nearest (the first on a tie) and the arc length there. The same operations in the same order as
    the numpy reference of the tests (no fused multiply-adds), so the same bits, without its (P, S)
    temporaries: the planner projects a few points at a time, where numpy's per-call cost dominated."""
    out = np.empty(xy.shape[0])
    for p in range(xy.shape[0]):
        x, y = xy[p, 0], xy[p, 1]
        best, best_k, best_u = np.inf, 0, 0.0
        for k in range(a.shape[0]):
            u = ((x - a[k, 0]) * d[k, 0] + (y - a[k, 1]) * d[k, 1]) / seg_len2[k]
            u = min(max(u, 0.0), 1.0)
            ex = x - (a[k, 0] + u * d[k, 0])
            ey = y - (a[k, 1] + u * d[k, 1])
            dist2 = ex * ex + ey * ey
            if dist2 < best:
                best, best_k, best_u = dist2, k, u
        out[p] = s[best_k] + best_u * seg_len[best_k]
    return out


@njit(cache=True)
def _positions(s, path_s, x, y):
    """:meth:`Movement.position` for arc lengths ``s (P,)``: numba's ``np.interp``, numpy's algorithm and
    results, on both coordinates in one call."""
    out = np.empty((s.shape[0], 2))
    out[:, 0] = np.interp(s, path_s, x)
    out[:, 1] = np.interp(s, path_s, y)
    return out


@njit(cache=True)
def _headings_at(s, path_s, segment_heading):
    """:meth:`Movement.heading` for arc lengths ``s (P,)``: the heading of the segment containing each
    (the last knot at or before it, clamped to the first and last segments), looked up."""
    out = np.empty(s.shape[0])
    last = path_s.shape[0] - 2
    for p in range(s.shape[0]):
        k = np.searchsorted(path_s, s[p], side="right") - 1
        out[p] = segment_heading[min(max(k, 0), last)]
    return out


@dataclass(frozen=True)
class Arm:
    """One two-way road meeting the junction.

    Attributes:
        index: its slot, 0 south, 1 east, 2 north, 3 west (see the module docstring).
        name: the slot's name, ``ARM_NAMES[index]``.
        angle_rad: the direction from the centre out along the arm (rad, counterclockwise from +x, in
            the network's coordinates).
        in_edge: SUMO's id of the edge that enters the junction from this arm.
        out_edge: SUMO's id of the edge that leaves the junction along this arm.
    """

    index: int
    name: str
    angle_rad: float
    in_edge: str
    out_edge: str


@dataclass(frozen=True, eq=False)
class Movement:
    """One origin-arm to destination-arm path through the junction: the centreline of the lanes a car
    drives, as a polyline in the network's coordinates parameterised by arc length ``s`` (m, 0 at the
    start of the first lane). A vehicle's ``s_m`` (:class:`~mtp_sumo.state.VehicleState`) is its front
    bumper's arc length on it; ``position(s_m - CAR_LENGTH_M / 2)`` is its centre.

    Attributes:
        origin: the origin arm's slot (0 south, 1 east, 2 north, 3 west).
        destination: the destination arm's slot.
        turn: ``"right"``, ``"straight"`` or ``"left"``.
        edges: the route: the normal edges in driving order, the approach edge and the exit edge among
            them (more than two where the road was followed up- or downstream, see the module docstring).
        lanes: every lane of the path in driving order: the followed lanes upstream, the approach lane,
            the junction's internal lane(s), the exit lane, the followed lanes downstream (with the
            internal lanes of the nodes passed on the way).
        lane_offsets_m: per lane id, the arc length at which it starts (m).
        xy: ``(P, 2)`` the polyline's vertices (m).
        s: ``(P,)`` the arc length of each vertex (m), ``s[0] = 0``.
        stop_line_s: the arc length where the junction (its first internal lane) begins (m).
        exit_s: the arc length where the exit lane begins (m).
        centre_s: the arc length of the path's point nearest the junction centre (m).
        centre: the junction centre (m, network coordinates).
        speed_limit_mps: the lowest speed limit of the route's lanes (m/s); a driver's target speed is
            capped at it.
        approach_lane: the lane that enters the junction (default: the first of ``lanes``).
        exit_lane: the lane that leaves it (default: the last of ``lanes``).
        route_lanes: the normal lane used on each edge of ``edges``.
        approach_end: why the path begins where it does, e.g. "a dead end at junction N" (for error
            messages).
        exit_end: why it ends where it does.
        lane_speeds_mps: every lane's speed limit (m/s), internal lanes' (SUMO's turning speeds)
            included.
        lane_lengths_m: every lane's length as SUMO moves cars along it (the net's ``length``, m), which
            can differ from its shape's, what ``lane_offsets_m`` measure.
    """

    origin: int
    destination: int
    turn: str
    edges: tuple[str, ...]
    lanes: tuple[str, ...]
    lane_offsets_m: dict[str, float]
    xy: np.ndarray
    s: np.ndarray
    stop_line_s: float
    exit_s: float
    centre_s: float
    centre: tuple[float, float] = field(repr=False, default=(0.0, 0.0))
    speed_limit_mps: float = math.inf
    approach_lane: str = ""
    exit_lane: str = ""
    route_lanes: tuple[str, ...] = ()
    approach_end: str = ""
    exit_end: str = ""
    lane_speeds_mps: dict[str, float] = field(default_factory=dict, repr=False)
    lane_lengths_m: dict[str, float] = field(default_factory=dict, repr=False)

    def __post_init__(self):
        if not self.approach_lane:
            object.__setattr__(self, "approach_lane", self.lanes[0])
        if not self.exit_lane:
            object.__setattr__(self, "exit_lane", self.lanes[-1])
        if not self.route_lanes:
            object.__setattr__(self, "route_lanes", (self.lanes[0], self.lanes[-1]))

    @property
    def junction_lanes(self) -> tuple[str, ...]:
        """The internal lanes through the junction itself (between the approach and the exit lane)."""
        i, j = self.lanes.index(self.approach_lane), self.lanes.index(self.exit_lane)
        return self.lanes[i + 1:j]

    @property
    def exit_lanes(self) -> tuple[str, ...]:
        """The exit lane and every lane after it."""
        return self.lanes[self.lanes.index(self.exit_lane):]

    def departure(self, s_m: float) -> tuple[int, str, float, float]:
        """Where a car whose front bumper is to be at arc length ``s_m`` on the approach departs: the index
        in ``edges`` of its edge, that edge's lane, the position along that lane (m) and the arc length
        that position is. SUMO inserts cars on normal lanes only: a point inside a node passed upstream
        becomes the start of the lane after it (at most that node's internal length on; at the very end of
        the lane before it, SUMO refuses insertions at speed: "slow lane ahead")."""
        k = 0
        for i, lane in enumerate(self.route_lanes):
            if self.lane_offsets_m[lane] <= s_m + 1e-9:
                k = i
            if lane == self.approach_lane:
                break
        lane = self.route_lanes[k]
        start = self.lane_offsets_m[lane]
        after = self.lanes[self.lanes.index(lane) + 1] if lane != self.lanes[-1] else None
        end = self.lane_offsets_m[after] if after is not None else self.length_m
        if s_m > end - 0.1 and lane != self.approach_lane:  # inside the node after this lane: the next edge
            k += 1
            lane = self.route_lanes[k]
            start = self.lane_offsets_m[lane]
            return k, lane, 0.0, start
        pos = min(max(s_m - start, 0.0), end - start)
        return k, lane, pos, start + pos

    def departure_speed_mps(self, s_m: float, speed_mps: float, decel_mps2: float, step_s: float) -> float:
        """The highest speed up to ``speed_mps`` at which a car starting at arc length ``s_m`` can brake, at
        ``decel_mps2`` with a 20% margin, to the speed limit of every lane ahead by the time it reaches it
        (SUMO refuses an insertion that cannot: "slow lane ahead"). A slower lane that starts less than one
        step (``step_s``) of travel at its own limit ahead is that limit itself: SUMO's insertion check
        (MSCFModel::freeSpeed) asks no braking there, only that limit. Real maps put a sharp bend's slow
        internal lane a few metres after a start; on the bundled cross this is always ``speed_mps``."""
        v = float(speed_mps)
        for lane, start in self.lane_offsets_m.items():
            limit = self.lane_speeds_mps.get(lane, math.inf)
            if start > s_m and limit < v:
                gap = start - s_m
                v = limit if gap < limit * step_s else min(v, math.sqrt(limit * limit + 2.0 * 0.8 * decel_mps2 * gap))
        return v

    def lane_position(self, lane_id: str, s_m: float) -> float:
        """Arc length ``s_m`` of the path as a position along one of its lanes (m)."""
        return s_m - self.lane_offsets_m[lane_id]

    @property
    def key(self) -> tuple[int, int]:
        return (self.origin, self.destination)

    @property
    def length_m(self) -> float:
        return float(self.s[-1])

    def position(self, s: np.ndarray | float) -> np.ndarray:
        """Points at arc length ``s`` (any shape) -> shape ``s.shape + (2,)``; clamped to the path."""
        s = np.asarray(s, dtype=float)
        return _positions(np.ascontiguousarray(s.reshape(-1)), self.s, self._x, self._y).reshape(s.shape + (2,))

    @cached_property
    def _x(self) -> np.ndarray:
        return np.ascontiguousarray(self.xy[:, 0])

    @cached_property
    def _y(self) -> np.ndarray:
        return np.ascontiguousarray(self.xy[:, 1])

    def heading(self, s: np.ndarray | float) -> np.ndarray:
        """Heading (rad, counterclockwise from +x) of the segment containing ``s``, any shape: each
        segment's heading computed once (numpy's ``arctan2``), looked up in a
        compiled loop (the MPC asks for thousands of points per call)."""
        s = np.asarray(s, dtype=float)
        return _headings_at(np.ascontiguousarray(s.reshape(-1)), self.s, self._segment_headings).reshape(s.shape)

    @cached_property
    def _segment_headings(self) -> np.ndarray:
        """Each segment's heading (rad), from its vector in :attr:`_segments`."""
        d = self._segments[1]
        return np.arctan2(d[:, 1], d[:, 0])

    @cached_property
    def _segments(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The polyline's segments, for :meth:`project`: starts (S, 2), vectors (S, 2), squared lengths and
        lengths (S,)."""
        a = self.xy[:-1]
        d = self.xy[1:] - a
        seg_len2 = np.maximum((d * d).sum(axis=1), 1e-12)
        return a, d, seg_len2, np.sqrt(seg_len2)

    def project(self, xy: np.ndarray) -> np.ndarray:
        """Arc length (m) of the nearest point on the path for each point of ``xy`` (..., 2) -> (...)."""
        xy = np.asarray(xy, dtype=float)
        a, d, seg_len2, seg_len = self._segments  # (S, 2) segment starts and vectors
        flat = np.ascontiguousarray(xy.reshape(-1, 2))
        return _project_points(flat, a, d, seg_len2, seg_len, self.s).reshape(xy.shape[:-1])

    @cached_property
    def _approach_profile(self) -> tuple[np.ndarray, np.ndarray]:
        """2000 arc lengths from the start to the centre and the path's distance (m) from the centre there."""
        ss = np.linspace(0.0, self.centre_s, 2000)
        return ss, np.linalg.norm(self.position(ss) - np.asarray(self.centre), axis=1)

    @cached_property
    def _exit_profile(self) -> tuple[np.ndarray, np.ndarray]:
        """2000 arc lengths from the centre to the end and the path's distance (m) from the centre there."""
        ss = np.linspace(self.centre_s, self.length_m, 2000)
        return ss, np.linalg.norm(self.position(ss) - np.asarray(self.centre), axis=1)

    def s_at_distance_before_centre(self, distance_m: float) -> float:
        """Arc length on the approach at which the path is ``distance_m`` from the centre."""
        ss, d = self._approach_profile
        if distance_m > d[0]:
            end = f"; {self.approach_end}" if self.approach_end else ""
            raise GeometryError(
                f"start distance {distance_m:.1f} m exceeds the approach length ({d[0]:.1f} m from the centre"
                f"{end})")
        return float(np.interp(-distance_m, -d, ss))  # d decreases along ss

    def s_at_distance_after_centre(self, distance_m: float) -> float:
        """Arc length on the exit at which the path is ``distance_m`` from the centre."""
        ss, d = self._exit_profile
        if distance_m > d[-1]:
            end = f"; {self.exit_end}" if self.exit_end else ""
            raise GeometryError(
                f"distance {distance_m:.1f} m exceeds the exit arm ({d[-1]:.1f} m from the centre{end})")
        return float(np.interp(distance_m, d, ss))


@dataclass(frozen=True)
class ConflictZone:
    """Where movement ``a`` and movement ``b`` come within :data:`CONFLICT_DISTANCE_M` of each other
    (their centrelines). ``Intersection.conflicts`` holds each zone under both orders, ``(a, b)`` and
    ``(b, a)``.

    Attributes:
        a: movement a's ``(origin, destination)``.
        b: movement b's.
        a_in_s: the arc length along a's path where the zone begins (m).
        a_out_s: where it ends along a's path (m).
        b_in_s: where it begins along b's path (m).
        b_out_s: where it ends along b's path (m).
        kind: ``"cross"`` (the paths cross) or ``"merge"`` (they lead to the same destination arm);
            ``"diverge"`` for :meth:`Intersection.diverge` (two movements from one approach lane).
    """

    a: tuple[int, int]
    b: tuple[int, int]
    a_in_s: float
    a_out_s: float
    b_in_s: float
    b_out_s: float
    kind: str

    def swapped(self) -> "ConflictZone":
        return ConflictZone(self.b, self.a, self.b_in_s, self.b_out_s, self.a_in_s, self.a_out_s, self.kind)


@dataclass(frozen=True, eq=False)
class PackedPaths:
    """Movements' polylines in flat arrays, so that compiled code can visit several paths in one call:
    path ``p`` (in the intersection's movement order) has segments ``seg[p]:seg[p + 1]`` of
    :meth:`Movement.project`'s arrays and knots ``knot[p]:knot[p + 1]`` of :meth:`Movement.position`'s.

    Attributes:
        origins: ``(P,)`` the origin arm of each path.
        destinations: ``(P,)`` the destination arm of each path.
        seg: ``(P + 1,)`` segment offsets.
        starts: ``(S, 2)`` segment starts (m).
        vectors: ``(S, 2)`` segment vectors (m).
        len2: ``(S,)`` squared segment lengths (m^2).
        lengths: ``(S,)`` segment lengths (m).
        knot: ``(P + 1,)`` knot offsets.
        s: ``(K,)`` the arc length at each knot (m).
        x: ``(K,)`` knot x (m).
        y: ``(K,)`` knot y (m).
    """

    origins: np.ndarray
    destinations: np.ndarray
    seg: np.ndarray
    starts: np.ndarray
    vectors: np.ndarray
    len2: np.ndarray
    lengths: np.ndarray
    knot: np.ndarray
    s: np.ndarray
    x: np.ndarray
    y: np.ndarray

    @staticmethod
    def of(movements: list["Movement"]) -> "PackedPaths":
        segments = [m._segments for m in movements]
        return PackedPaths(
            np.array([m.origin for m in movements], np.int64), np.array([m.destination for m in movements], np.int64),
            np.cumsum([0] + [len(a) for a, _, _, _ in segments]).astype(np.int64),
            np.ascontiguousarray(np.concatenate([a for a, _, _, _ in segments])),
            np.ascontiguousarray(np.concatenate([d for _, d, _, _ in segments])),
            np.concatenate([l2 for _, _, l2, _ in segments]), np.concatenate([ln for _, _, _, ln in segments]),
            np.cumsum([0] + [len(m.s) for m in movements]).astype(np.int64),
            np.concatenate([m.s for m in movements]), np.concatenate([m._x for m in movements]),
            np.concatenate([m._y for m in movements]))


@dataclass(frozen=True, eq=False)
class Intersection:
    """One junction's geometry, in the network's coordinates (m); :meth:`to_frame` turns them into the
    intersection frame the models see (the centre at the origin, arm 0 along -y).

    Attributes:
        net_file: the ``.net.xml`` it was read from.
        junction_id: SUMO's id of the junction.
        centre: the junction's centre (m).
        arms: its three or four arms, by slot.
        movements: per ``(origin, destination)`` slot pair, the movement's path.
        conflicts: per pair of movements ``(a, b)``, where their paths meet (both orders; pairs from
            the same origin arm, which car-following handles, and pairs that never meet are absent).
    """

    net_file: Path
    junction_id: str
    centre: tuple[float, float]
    arms: tuple[Arm, ...]
    movements: dict[tuple[int, int], Movement]
    conflicts: dict[tuple[tuple[int, int], tuple[int, int]], ConflictZone]

    @property
    def arm_slots(self) -> tuple[int, ...]:
        """The slots of the junction's arms (0 south, 1 east, 2 north, 3 west), in order: three on a T."""
        return tuple(arm.index for arm in self.arms)

    def arm(self, slot: int | str) -> Arm:
        """The arm in a slot (0 south, 1 east, 2 north, 3 west); a T junction lacks one of them."""
        k = arm_index(slot)
        for arm in self.arms:
            if arm.index == k:
                return arm
        raise MissingArmError(f"junction {self.junction_id} has no {ARM_NAMES[k]} arm "
                              f"(its arms: {', '.join(a.name for a in self.arms)})", k)

    def movement(self, origin: int | str, destination: int | str) -> Movement:
        key = (arm_index(origin), arm_index(destination))
        for k in key:
            self.arm(k)  # a missing arm (T junction) says so
        if key not in self.movements:
            raise GeometryError(f"no movement from arm {key[0]} to arm {key[1]} at junction {self.junction_id}")
        return self.movements[key]

    def conflict(self, a: tuple[int, int], b: tuple[int, int]) -> ConflictZone | None:
        return self.conflicts.get((a, b))

    def diverge(self, a: tuple[int, int], b: tuple[int, int]) -> ConflictZone | None:
        """Where two movements from the same approach lane part (kind ``"diverge"``): from the stop line to
        where their paths, at the same distance past it, are first :data:`CONFLICT_DISTANCE_M` apart. A car
        behind another that turns off elsewhere clears the other's rear only past that point (on the approach
        lane SUMO's car-following keeps them apart, inside the junction it does not). None for the same
        movement or different approaches."""
        ma, mb = self.movements[a], self.movements[b]
        if ma.origin != mb.origin or a == b:
            return None
        off = np.arange(0.0, min(ma.length_m - ma.stop_line_s, mb.length_m - mb.stop_line_s), _SAMPLE_M)
        apart = np.linalg.norm(ma.position(ma.stop_line_s + off) - mb.position(mb.stop_line_s + off), axis=1)
        k = np.flatnonzero(apart >= CONFLICT_DISTANCE_M)
        end = float(off[k[0]]) if len(k) else float(off[-1])
        return ConflictZone(a, b, ma.stop_line_s, ma.stop_line_s + end, mb.stop_line_s, mb.stop_line_s + end,
                            "diverge")

    @cached_property
    def packed_paths(self) -> "PackedPaths":
        """Every movement's polyline in flat arrays (:class:`PackedPaths`), built once."""
        return PackedPaths.of(list(self.movements.values()))

    # ------------------------------------------------------------ the intersection frame
    @property
    def frame_rotation_rad(self) -> float:
        """The turn (rad, counterclockwise) from the net's axes to the intersection frame, in which arm 0
        (south) points exactly along -y (on a T junction without a south arm: the east arm along +x): 0 on
        the bundled cross (and below 1e-9 rad counts as 0)."""
        first = self.arms[0]  # the lowest slot present: south, or on a T without one, east
        rot = _wrap_rad(-math.pi / 2 + first.index * math.pi / 2 - first.angle_rad)
        return 0.0 if abs(rot) < 1e-9 else rot

    @property
    def frame_is_identity(self) -> bool:
        """The net's coordinates already are the intersection frame (the bundled cross)."""
        return self.centre == (0.0, 0.0) and self.frame_rotation_rad == 0.0

    def to_frame(self, xy: np.ndarray, heading_rad: np.ndarray | None = None):
        """Net coordinates (..., 2) -> the intersection frame: the junction centre at the origin, arm 0
        along -y (what the models see; datasets are recorded in it). With ``heading_rad`` (...) returns
        ``(xy, heading)``. The identity, returning its inputs unchanged, where the net already is that
        frame."""
        xy = np.asarray(xy, dtype=float)
        if self.frame_is_identity:
            return xy if heading_rad is None else (xy, np.asarray(heading_rad, dtype=float))
        rot = self.frame_rotation_rad
        c, s = math.cos(rot), math.sin(rot)
        d = xy - np.asarray(self.centre)
        out = np.stack([c * d[..., 0] - s * d[..., 1], s * d[..., 0] + c * d[..., 1]], axis=-1)
        if heading_rad is None:
            return out
        h = _wrap_rad(np.asarray(heading_rad, dtype=float) + rot)
        return out, h

    def from_frame(self, xy: np.ndarray) -> np.ndarray:
        """The intersection frame (..., 2) -> net coordinates (the inverse of :meth:`to_frame`)."""
        xy = np.asarray(xy, dtype=float)
        if self.frame_is_identity:
            return xy
        rot = self.frame_rotation_rad
        c, s = math.cos(rot), math.sin(rot)
        out = np.stack([c * xy[..., 0] + s * xy[..., 1], -s * xy[..., 0] + c * xy[..., 1]], axis=-1)
        return out + np.asarray(self.centre)

    def arm_of_edge(self, edge_id: str) -> int | None:
        for arm in self.arms:
            if edge_id in (arm.in_edge, arm.out_edge):
                return arm.index
        return None


def _angle_of(points: np.ndarray, centre: np.ndarray) -> float:
    d = points - centre
    return math.atan2(d[1], d[0])


def _turn_name(origin_angle: float, destination_angle: float) -> str:
    # Heading in = opposite of origin arm direction; heading out = destination arm direction.
    heading_in = origin_angle + math.pi
    delta = _wrap_rad(destination_angle - heading_in)
    if abs(delta) < math.radians(45):
        return "straight"
    return "left" if delta > 0 else "right"


def _lane_chain(net, conn) -> list[str]:
    """Approach lane, internal lane(s), exit lane.

    A connection that waits inside the junction (typically a left turn at a traffic light or
    on several lanes) is split by an internal junction into two internal lanes, ``:J_3_0``
    then ``:J_16_0``: sumolib lists the second as the ``via`` of the first lane's outgoing
    connection to the same exit lane. Older nets may instead connect one internal lane to
    the next directly; both are followed.
    """
    target = conn.getToLane().getID()
    lanes = [conn.getFromLane().getID()]
    via = conn.getViaLaneID()
    while via:
        if via in lanes or len(lanes) > 8:
            raise GeometryError(f"internal lanes after {lanes[0]} loop back on themselves")
        lanes.append(via)
        outgoing = [c for c in net.getLane(via).getOutgoing() if c.getToLane() is not None]
        to_target = [c for c in outgoing if c.getToLane().getID() == target]
        if to_target:
            via = to_target[0].getViaLaneID() or ""
        else:
            internal = [c.getToLane().getID() for c in outgoing if c.getToLane().getID().startswith(":")]
            via = internal[0] if internal else ""
    lanes.append(target)
    return lanes


def _build_path(net, lanes: list[str]) -> tuple[np.ndarray, np.ndarray, dict[str, float]]:
    """Join the lanes' shapes into one polyline; returns (xy (P,2), s (P,), lane start offsets).

    Consecutive lanes of a SUMO path share their end and start points; a duplicated point
    is dropped. Should a lane start elsewhere, the polyline bridges the gap with a straight
    segment and the lane's offset is the arc length at its first point.
    """
    pts: list[tuple[float, float]] = []
    s_list: list[float] = []
    offsets: dict[str, float] = {}
    for lane_id in lanes:
        shape = [(float(p[0]), float(p[1])) for p in net.getLane(lane_id).getShape()]
        for i, p in enumerate(shape):
            if not pts:
                pts.append(p)
                s_list.append(0.0)
            else:
                step = math.dist(pts[-1], p)
                if step > 1e-6:
                    pts.append(p)
                    s_list.append(s_list[-1] + step)
            if i == 0:
                offsets[lane_id] = s_list[-1]
    return np.asarray(pts, dtype=float), np.asarray(s_list, dtype=float), offsets


#: Distance (m) back from the junction at which an arm's direction is measured.
_ARM_PROBE_M = 15.0


def _point_along(shape: list, distance_m: float) -> np.ndarray:
    """The point ``distance_m`` along a polyline from its first vertex (its last if too short)."""
    pts = np.asarray([p[:2] for p in shape], dtype=float)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    d = min(distance_m, float(s[-1]))
    return np.array([np.interp(d, s, pts[:, 0]), np.interp(d, s, pts[:, 1])])


def _is_road(edge) -> bool:
    """A normal edge cars may use (not internal, crossing, walking area, footpath, rail)."""
    return edge.getFunction() in ("", "normal") and edge.allows("passenger")


def _lateral(edge, lane, at_end: bool) -> float:
    """Signed lateral position (m, positive to the left of travel) of a lane's end (or start)."""
    ref = np.asarray([p[:2] for p in edge.getLanes()[0].getShape()], dtype=float)
    d = ref[-1] - ref[-2] if at_end else ref[1] - ref[0]
    d = d / max(np.linalg.norm(d), 1e-9)
    shape = lane.getShape()
    p = np.asarray(shape[-1][:2] if at_end else shape[0][:2], dtype=float)
    return float(d[0] * p[1] - d[1] * p[0])


def _pick_connection(conns: list, turn: str):
    """The connection a car making ``turn`` uses: the lane on the side it turns to.

    Right turns take the rightmost approach lane into the rightmost exit lane, left turns
    the leftmost into the leftmost (by geometry, so left-hand nets work too), straight
    movements the kerb lane (index 0) into index 0 or the lowest index connected.
    """
    if turn == "straight":
        return min(conns, key=lambda c: (c.getFromLane().getIndex(), c.getToLane().getIndex()))
    sign = 1.0 if turn == "left" else -1.0
    return max(conns, key=lambda c: (
        round(sign * _lateral(c.getFrom(), c.getFromLane(), True), 3),
        round(sign * _lateral(c.getTo(), c.getToLane(), False), 3)))


def _conflict_zone(ma: Movement, mb: Movement) -> ConflictZone | None:
    if ma.origin == mb.origin:
        return None  # same approach lane: car-following handles it
    lo_a, hi_a = ma.stop_line_s - 1.0, min(ma.exit_s + 8.0, ma.length_m)
    lo_b, hi_b = mb.stop_line_s - 1.0, min(mb.exit_s + 8.0, mb.length_m)
    sa = np.arange(lo_a, hi_a, _SAMPLE_M)
    sb = np.arange(lo_b, hi_b, _SAMPLE_M)
    pa, pb = ma.position(sa), mb.position(sb)
    dist = np.linalg.norm(pa[:, None, :] - pb[None, :, :], axis=2)
    close = dist < CONFLICT_DISTANCE_M
    if not close.any():
        return None
    ia = np.flatnonzero(close.any(axis=1))
    ib = np.flatnonzero(close.any(axis=0))
    kind = "merge" if ma.destination == mb.destination else "cross"
    return ConflictZone(ma.key, mb.key, float(sa[ia[0]]), float(sa[ia[-1]]), float(sb[ib[0]]),
                        float(sb[ib[-1]]), kind)


def _direction(shape: list, at_end: bool) -> float:
    """Heading (rad) of a polyline's last segment (or first)."""
    a, b = (shape[-2], shape[-1]) if at_end else (shape[0], shape[1])
    return math.atan2(b[1] - a[1], b[0] - a[0])


def _turn_between(before, after) -> float:
    """How much the road turns (rad, absolute) from edge ``before`` into edge ``after``."""
    d = _direction(after.getShape(), False) - _direction(before.getShape(), True)
    return abs(_wrap_rad(d))


def next_road_edge(edge, upstream: bool) -> tuple[object | None, str]:
    """The road edge that continues ``edge`` through its start node (``upstream``) or its end node: the
    road edge connected to it that turns least, within :data:`ROAD_CONTINUES_RAD` (never its reverse).
    Returns ``(edge, "")`` or ``(None, why the road ends there)``."""
    node = edge.getFromNode() if upstream else edge.getToNode()
    if node.getType() in _TLS_TYPES:
        return None, f"traffic lights at junction {node.getID()}"
    links = edge.getIncoming() if upstream else edge.getOutgoing()
    candidates = []
    for other, conns in links.items():
        reverse = (other.getFromNode().getID() == edge.getToNode().getID()
                   and other.getToNode().getID() == edge.getFromNode().getID())
        if not _is_road(other) or reverse:
            continue  # not a road, or the same road the other way (a U-turn)
        if all(c.getDirection() in ("t", "T") for c in conns):
            continue
        turn = _turn_between(other, edge) if upstream else _turn_between(edge, other)
        if turn < ROAD_CONTINUES_RAD:
            candidates.append((turn, other.getID(), other))
    if not candidates:
        kind = "a dead end" if not any(_is_road(o) for o in links) else "no road continuing straight"
        return None, f"{kind} at junction {node.getID()}"
    return min(candidates, key=lambda c: c[:2])[2], ""


def follow_road(edge, upstream: bool, reach_m: float, length_m: float | None = None,
                stop_node: str | None = None) -> tuple[list, float, str]:
    """The edges that continue ``edge`` upstream (nearest first) or downstream until the road covers
    ``reach_m`` (``length_m``: what ``edge`` itself counts, default its length; nodes' internal lengths
    are not counted). Stops where :func:`next_road_edge` does, on coming back to an edge already taken
    or to ``stop_node`` (the junction itself). Returns ``(edges, length covered, why it stopped)``, the
    reason empty if the reach was met."""
    covered = float(edge.getLength()) if length_m is None else float(length_m)
    chain: list = []
    seen = {edge.getID()}
    current = edge
    while covered < reach_m:
        nxt, why = next_road_edge(current, upstream)
        if nxt is None:
            return chain, covered, why
        node = nxt.getToNode() if upstream else nxt.getFromNode()
        if nxt.getID() in seen or (stop_node is not None and (nxt.getFromNode() if upstream else
                                                              nxt.getToNode()).getID() == stop_node):
            return chain, covered, f"the road comes back to junction {stop_node or node.getID()}"
        seen.add(nxt.getID())
        chain.append(nxt)
        covered += float(nxt.getLength())
        current = nxt
    return chain, covered, ""


def _followed_lanes(net, lane, edges: list, upstream: bool) -> tuple[list[str], list[str], str]:
    """Map a chain of followed edges (:func:`follow_road`) onto lanes from ``lane`` (a sumolib lane): per
    edge the lane connected to the previous one (the lowest index), with the internal lanes of the node
    between. Returns ``(lanes in driving order, excluding lane; the normal lanes among them; why the
    chain was cut short, or "")``: it stops early where no lane of the next edge connects."""
    path: list[str] = []
    normal: list[str] = []
    current = lane
    for edge in edges:
        if upstream:
            conns = [c for c in edge.getOutgoing().get(current.getEdge(), [])
                     if c.getToLane().getID() == current.getID() and c.getFromLane().allows("passenger")]
        else:
            conns = [c for c in current.getEdge().getOutgoing().get(edge, [])
                     if c.getFromLane().getID() == current.getID() and c.getToLane().allows("passenger")]
        if not conns:
            return path, normal, f"no lane of edge {edge.getID()} connects to lane {current.getID()}"
        if upstream:
            conn = min(conns, key=lambda c: c.getFromLane().getIndex())
            piece = _lane_chain(net, conn)[:-1]  # its lane and the node's internal lanes
            path, current = piece + path, conn.getFromLane()
            normal.insert(0, piece[0])
        else:
            conn = min(conns, key=lambda c: c.getToLane().getIndex())
            piece = _lane_chain(net, conn)[1:]  # the node's internal lanes and its lane
            path, current = path + piece, conn.getToLane()
            normal.append(piece[-1])
    return path, normal, ""


#: an incoming and an outgoing road edge at most this far apart in direction form one two-way arm
ARM_PAIR_TOLERANCE_RAD = math.radians(45)


def pair_arms(incoming: list, outgoing: list, centre: np.ndarray) -> tuple[list[tuple[float, str, str]], list[str]]:
    """Two-way arms from a junction's incoming and outgoing road edges: each incoming edge (by id) takes the
    free outgoing edge closest in direction, if within :data:`ARM_PAIR_TOLERANCE_RAD`. An arm's direction is
    measured from the centre to a point _ARM_PROBE_M back along the edge from the junction (robust to edges
    that curve further away). Returns ``(mean direction rad, in id, out id)`` per arm, in the incoming
    edges' id order, and the ids of the incoming edges left without a partner."""
    in_angles = {e.getID(): _angle_of(_point_along(e.getShape()[::-1], _ARM_PROBE_M), centre) for e in incoming}
    out_angles = {e.getID(): _angle_of(_point_along(e.getShape(), _ARM_PROBE_M), centre) for e in outgoing}
    arms, unpaired, used_out = [], [], set()
    for in_id, a_in in sorted(in_angles.items()):
        free = [o for o in sorted(out_angles) if o not in used_out]
        if not free:
            unpaired.append(in_id)
            continue
        best = min(free, key=lambda o: abs(_wrap_rad(out_angles[o] - a_in)))
        if abs(_wrap_rad(out_angles[best] - a_in)) > ARM_PAIR_TOLERANCE_RAD:
            unpaired.append(in_id)
            continue
        used_out.add(best)
        mean = math.atan2(math.sin(a_in) + math.sin(out_angles[best]), math.cos(a_in) + math.cos(out_angles[best]))
        arms.append((mean, in_id, best))
    return arms, unpaired


def _end_note(direction: str, followed: list, why: str) -> str:
    """E.g. "followed 2 more edges upstream to a dead end at junction N" (empty if nothing to say)."""
    if not why:
        return ""
    more = f"followed {len(followed)} more edge{'s' if len(followed) != 1 else ''} {direction} to " if followed \
        else ""
    return more + why


def _t_junction_slots(angles: list[float]) -> list[int]:
    """The slots (0 south, 1 east, 2 north, 3 west) of a three-arm junction's arms, given counterclockwise
    from south: the assignment, in the same circular order, with the least squared angle between each
    arm and its slot's compass direction (a T with its stem to the south and a road east-west is south,
    east and west; the missing slot is the fourth)."""
    best = None
    for missing in range(4):
        free = [k for k in range(4) if k != missing]
        for shift in range(3):
            slots = free[shift:] + free[:shift]
            cost = sum(_wrap_rad(a - (-math.pi / 2 + k * math.pi / 2)) ** 2 for a, k in zip(angles, slots))
            if best is None or round(cost, 9) < round(best[0], 9):
                best = (cost, slots)
    return best[1]


def compass_slots(angles_rad: list[float]) -> list[int]:
    """The slot (0 south, 1 east, 2 north, 3 west) of each of a junction's three or four arms, given their
    directions (rad, counterclockwise from east) in any order; returned in that order. Four arms take the
    slots counterclockwise, starting with the arm closest to due south (within 1e-6 rad of a tie, the one
    counterclockwise of south: an arm pointing due south comes first despite rounding); three arms take
    those of :func:`_t_junction_slots`."""
    if len(angles_rad) not in (3, 4):
        raise ValueError(f"{len(angles_rad)} arms: only three or four take the compass slots")
    ccw = sorted(range(len(angles_rad)), key=lambda i: (angles_rad[i] + math.pi / 2) % (2 * math.pi))
    if len(ccw) == 4:
        offsets = [((angles_rad[i] + math.pi / 2 + math.pi) % (2 * math.pi)) - math.pi for i in ccw]
        first = min(range(4), key=lambda p: (round(abs(offsets[p]), 6), -offsets[p]))
        slots_ccw = [(p - first) % 4 for p in range(4)]
    else:
        slots_ccw = _t_junction_slots([angles_rad[i] for i in ccw])
    slots = [0] * len(ccw)
    for p, i in enumerate(ccw):
        slots[i] = slots_ccw[p]
    return slots


def junction_not_found(junction_id: str, net_file: Path | str) -> str:
    """The one line for a junction id that ``net_file`` does not have: it names the command that lists the
    junctions a scenario can use there."""
    import shlex

    return (f"junction {junction_id!r} not found in {Path(net_file).name}; "
            f"`mtp-sumo network junctions {shlex.quote(str(net_file))}` lists the usable ones")


@lru_cache(maxsize=16)
def _load_cached(net_file: str, mtime_ns: int, junction_id: str) -> Intersection:
    import sumolib

    net = sumolib.net.readNet(net_file, withInternal=True)
    if not net.hasNode(junction_id):
        raise GeometryError(junction_not_found(junction_id, net_file))
    node = net.getNode(junction_id)
    centre = np.asarray(node.getCoord()[:2], dtype=float)
    incoming = [e for e in node.getIncoming() if _is_road(e)]
    outgoing = [e for e in node.getOutgoing() if _is_road(e)]
    if len(incoming) != len(outgoing) or len(incoming) not in (3, 4):
        raise GeometryError(
            f"junction {junction_id!r} has {len(incoming)} incoming and {len(outgoing)} outgoing roads; "
            "need three or four arms, each with an incoming and an outgoing edge")
    arms_raw, unpaired = pair_arms(incoming, outgoing, centre)
    if unpaired:
        raise GeometryError(
            f"junction {junction_id!r}: incoming edge {unpaired[0]} has no outgoing edge along the same arm; "
            "need three or four arms, each with an incoming and an outgoing edge")
    slots = compass_slots([t[0] for t in arms_raw])
    arms = tuple(sorted((Arm(k, ARM_NAMES[k], a, in_id, out_id) for k, (a, in_id, out_id) in zip(slots, arms_raw)),
                        key=lambda arm: arm.index))

    movements: dict[tuple[int, int], Movement] = {}
    for o in arms:
        in_edge = net.getEdge(o.in_edge)
        for d in arms:
            if d.index == o.index:
                continue
            conns = [c for c in in_edge.getOutgoing().get(net.getEdge(d.out_edge), [])
                     if c.getFromLane().allows("passenger") and c.getToLane().allows("passenger")]
            if not conns:
                continue
            turn = _turn_name(o.angle_rad, d.angle_rad)
            conn = _pick_connection(conns, turn)
            lanes = _lane_chain(net, conn)
            if len(lanes) < 3:
                raise GeometryError(
                    f"junction {junction_id!r} has no internal lanes (net built with no-internal-links?); "
                    "SUMO detects junction collisions only on internal lanes")
            core = lanes
            # real maps split roads into short edges: follow the road up- and downstream
            first, last = net.getLane(lanes[0]), net.getLane(lanes[-1])
            up_edges, _, approach_end = follow_road(first.getEdge(), True, APPROACH_REACH_M,
                                                    length_m=first.getLength(), stop_node=junction_id)
            up_lanes, up_normal, cut = _followed_lanes(net, first, up_edges, upstream=True)
            approach_end = cut or approach_end
            down_edges, _, exit_end = follow_road(last.getEdge(), False, EXIT_REACH_M,
                                                  length_m=last.getLength(), stop_node=junction_id)
            down_lanes, down_normal, cut = _followed_lanes(net, last, down_edges, upstream=False)
            exit_end = cut or exit_end
            lanes = [*up_lanes, *core, *down_lanes]
            route_lanes = [*up_normal, core[0], core[-1], *down_normal]
            edges = tuple(split_lane_id(lane)[0] for lane in route_lanes)
            if len(set(lanes)) != len(lanes):
                raise GeometryError(f"junction {junction_id!r}: the road followed from arm {o.name} to arm "
                                    f"{d.name} passes the same lane twice")
            xy, s, offsets = _build_path(net, lanes)
            ss = np.linspace(0, s[-1], 4000)
            pts = np.stack([np.interp(ss, s, xy[:, 0]), np.interp(ss, s, xy[:, 1])], axis=1)
            near = (ss >= offsets[core[0]]) & (ss <= offsets[core[-1]] + net.getLane(core[-1]).getLength())
            centre_s = float(ss[near][np.argmin(np.linalg.norm(pts[near] - centre, axis=1))])
            movements[(o.index, d.index)] = Movement(
                origin=o.index, destination=d.index, turn=turn, edges=edges,
                lanes=tuple(lanes), lane_offsets_m=offsets, xy=xy, s=s,
                stop_line_s=float(offsets[core[1]]), exit_s=float(offsets[core[-1]]), centre_s=centre_s,
                centre=(float(centre[0]), float(centre[1])),
                speed_limit_mps=float(min(net.getLane(lane).getSpeed() for lane in route_lanes)),
                approach_lane=core[0], exit_lane=core[-1], route_lanes=tuple(route_lanes),
                lane_speeds_mps={lane: float(net.getLane(lane).getSpeed()) for lane in lanes},
                lane_lengths_m={lane: float(net.getLane(lane).getLength()) for lane in lanes},
                approach_end=_end_note("upstream", up_edges, approach_end),
                exit_end=_end_note("downstream", down_edges, exit_end))
    conflicts = {}
    for ka, ma in movements.items():
        for kb, mb in movements.items():
            if ka < kb:
                zone = _conflict_zone(ma, mb)
                if zone is not None:
                    conflicts[(ka, kb)] = zone
                    conflicts[(kb, ka)] = zone.swapped()
    return Intersection(Path(net_file), junction_id, (float(centre[0]), float(centre[1])), arms, movements,
                        conflicts)


def load_intersection(net_file: Path | str, junction_id: str) -> Intersection:
    """Read the junction's geometry (cached per file version)."""
    path = Path(net_file).resolve()
    if not path.is_file():
        raise GeometryError(f"network file not found: {net_file}")
    return _load_cached(str(path), path.stat().st_mtime_ns, junction_id)
