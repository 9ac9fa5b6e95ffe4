"""Networks: build the bundled intersection, convert a user's, read the geometry."""

from __future__ import annotations

from pathlib import Path

from mtp_sumo.network.build import NetworkError, default_net_file, derive_unsignalised
from mtp_sumo.network.geometry import (ARM_NAMES, GeometryError, Intersection, MissingArmError, Movement,
                                       load_intersection)


def resolve_intersection(net_file: Path | str | None, junction_id: str) -> Intersection:
    """The intersection a scenario names: the bundled net when ``net_file`` is None, otherwise an
    unsignalised, right-of-way-disabled copy of the user's net (see :func:`derive_unsignalised`)."""
    if net_file is None:
        return load_intersection(default_net_file(), junction_id)
    return load_intersection(derive_unsignalised(Path(net_file), junction_id), junction_id)


__all__ = ["ARM_NAMES", "GeometryError", "Intersection", "MissingArmError", "Movement", "NetworkError",
           "default_net_file", "derive_unsignalised", "load_intersection", "resolve_intersection"]
