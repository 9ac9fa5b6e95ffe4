"""A family of four-arm junctions, so that a predictor can be trained on more than one geometry.

Each member is the bundled cross varied, drawn from a seed:

* **arm directions**: each arm's direction from the centre is its compass direction (arm 0 south, then
  east, north, west) turned by up to ``max_skew_deg`` (uniform, per arm): the arms meet at angles
  between 90 - 2 x skew and 90 + 2 x skew degrees;
* **lane width** (uniform in ``lane_widths_m``) and **corner radius** (the node's ``radius``, uniform
  in ``corner_radii_m``), which set the junction's size and the turning paths' curvature;
* one lane each way, 50 km/h, ``arm_length_m`` arms (500 m: the dataset episodes drive on after they
  finish), junction ``C`` of type ``right_before_left`` with every connection ``pass="true"``: right of
  way off, as on the bundled cross.

What the models see of the geometry: positions in the intersection frame (centre at the origin, arm 0
along -y, :meth:`~mtp_sumo.network.geometry.Intersection.to_frame`), in which a member's other arms
lie at their skewed angles. The geometry is not an input; the model has to read it from where the cars
are, which is what it must do on a real junction too.

Lane counts are not varied: every member has one lane each way (the grid's movements assume one
approach lane per arm).

``mtp-sumo network family OUT`` writes the members' nets, one dataset YAML per member (a template's
grid and drivers on that member's net) and ``family.json`` with every member's parameters.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

#: arm k's compass direction from the centre (degrees counterclockwise from east): S, E, N, W
COMPASS_DEG = (-90.0, 0.0, 90.0, 180.0)
ARM_NAMES = ("S", "E", "N", "W")
SPEED_MPS = 13.89  #: 50 km/h, as on the bundled cross


@dataclass(frozen=True)
class FamilyMember:
    """One junction of a family (SI units; angles in degrees)."""

    index: int
    arm_directions_deg: tuple[float, float, float, float]  #: per arm S, E, N, W, counterclockwise from east
    lane_width_m: float
    corner_radius_m: float
    arm_length_m: float

    @property
    def name(self) -> str:
        return f"junction_{self.index:02d}"


def draw_family(count: int, seed: int = 0, max_skew_deg: float = 20.0, lane_widths_m: tuple[float, float] = (2.9, 3.7),
                corner_radii_m: tuple[float, float] = (4.0, 14.0), arm_length_m: float = 500.0) -> list[FamilyMember]:
    """``count`` members drawn from ``seed`` (the same members for the same arguments)."""
    if count < 1:
        raise ValueError(f"count must be at least 1, got {count}")
    if not 0.0 <= max_skew_deg < 45.0:
        raise ValueError(f"max_skew_deg must be in [0, 45) so that arms keep their compass slots, got {max_skew_deg}")
    rng = np.random.default_rng([seed, 13])
    members = []
    for k in range(count):
        skews = rng.uniform(-max_skew_deg, max_skew_deg, size=4)
        members.append(FamilyMember(
            index=k, arm_directions_deg=tuple(round(c + float(s), 2) for c, s in zip(COMPASS_DEG, skews)),
            lane_width_m=round(float(rng.uniform(*lane_widths_m)), 2),
            corner_radius_m=round(float(rng.uniform(*corner_radii_m)), 2), arm_length_m=float(arm_length_m)))
    return members


def member_sources(member: FamilyMember) -> dict[str, str]:
    """The member's netconvert sources: ``{"nod": ..., "edg": ..., "con": ...}`` (XML text)."""
    nodes = [f'    <node id="C" x="0.0" y="0.0" type="right_before_left" radius="{member.corner_radius_m:g}"/>']
    for name, direction in zip(ARM_NAMES, member.arm_directions_deg):
        a = math.radians(direction)
        nodes.append(f'    <node id="{name}" x="{member.arm_length_m * math.cos(a):.2f}" '
                     f'y="{member.arm_length_m * math.sin(a):.2f}" type="dead_end"/>')
    edges = []
    for name in ARM_NAMES:
        for src, dst in ((name, "C"), ("C", name)):
            edges.append(f'    <edge id="{src}2{dst}" from="{src}" to="{dst}" numLanes="1" speed="{SPEED_MPS}" '
                         f'width="{member.lane_width_m:g}"/>')
    connections = [f'    <connection from="{o}2C" to="C2{d}" fromLane="0" toLane="0" pass="true"/>'
                   for o in ARM_NAMES for d in ARM_NAMES if o != d]
    header = f"<!-- mtp-sumo junction family member {member.index}: {json.dumps(asdict(member))} -->"
    return {"nod": "\n".join(['<?xml version="1.0" encoding="UTF-8"?>', header, "<nodes>", *nodes, "</nodes>"]) + "\n",
            "edg": "\n".join(['<?xml version="1.0" encoding="UTF-8"?>', header, "<edges>", *edges, "</edges>"]) + "\n",
            "con": "\n".join(['<?xml version="1.0" encoding="UTF-8"?>', header, "<connections>", *connections,
                              "</connections>"]) + "\n"}


def build_member(member: FamilyMember, out_dir: Path) -> Path:
    """Write the member's sources into ``out_dir`` and build ``out_dir/NAME.net.xml``."""
    from mtp_sumo.network.build import build_network

    out_dir.mkdir(parents=True, exist_ok=True)
    for ext, text in member_sources(member).items():
        (out_dir / f"{member.name}.{ext}.xml").write_text(text)
    return build_network(out_dir, member.name)


def write_family(out_dir: Path | str, members: list[FamilyMember], dataset_template: Path | str | None = None,
                 ) -> dict:
    """Build every member's net under ``out_dir/nets/`` and, given a dataset YAML, one dataset YAML per member
    under ``out_dir/datasets/`` (the template's grid, drivers and seed on that member's net, named
    ``<template>_<member>``). Writes ``out_dir/family.json``; returns what it holds."""
    import yaml

    from mtp_sumo.data.config import load_dataset_config, parse_dataset
    from mtp_sumo.network import resolve_intersection

    out_dir = Path(out_dir)
    entries = []
    template = None
    if dataset_template is not None:
        load_dataset_config(dataset_template)  # a bad template is one clear error, before any net is built
        template = yaml.safe_load(Path(dataset_template).read_text())
    for member in members:
        net = build_member(member, out_dir / "nets")
        intersection = resolve_intersection(net, "C")  # the member must be a usable four-arm junction
        if len(intersection.arms) != 4:
            raise ValueError(f"{net}: {len(intersection.arms)} arms, expected 4")
        entry = {**asdict(member), "net_file": str(net.relative_to(out_dir))}
        if template is not None:
            data = {**template, "name": f"{template.get('name', 'dataset')}_{member.name}",
                    "network": {"net_file": f"../nets/{net.name}", "junction": "C"}, "arm_length_m": None}
            path = out_dir / "datasets" / f"{data['name']}.yaml"
            path.parent.mkdir(parents=True, exist_ok=True)
            text = (f"# {Path(dataset_template).name}'s grid and drivers on junction family member {member.index} "
                    f"(mtp-sumo network family)\n" + yaml.safe_dump(data, sort_keys=False))
            parse_dataset(yaml.safe_load(text), base_dir=path.parent)  # it must load as it will be used
            path.write_text(text)
            entry["dataset"] = str(path.relative_to(out_dir))
        entries.append(entry)
    family = {"members": entries}
    (out_dir / "family.json").write_text(json.dumps(family, indent=2) + "\n")
    return family
