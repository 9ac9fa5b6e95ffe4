"""Where SUMO's programs are: PATH first, then eclipse-sumo's own bin folder (a venv that is not
activated has them there but not on PATH)."""

from __future__ import annotations

import os
import shutil
import sys
from functools import lru_cache


@lru_cache(maxsize=None)
def sumo_binary(name: str) -> str:
    """Absolute path of a SUMO program (``sumo``, ``sumo-gui``, ``netconvert``, ``netgenerate``)."""
    found = shutil.which(name) or shutil.which(name, path=os.path.dirname(sys.executable))
    if found:
        return os.path.abspath(found)  # a relative PATH entry (PATH=.venv/bin:...) must not depend on the cwd
    try:
        import sumo  # eclipse-sumo

        found = shutil.which(name, path=os.path.join(sumo.SUMO_HOME, "bin"))
    except ImportError:
        found = None
    if not found:
        raise FileNotFoundError(f"{name} not found on PATH or in eclipse-sumo (pip install eclipse-sumo)")
    return os.path.abspath(found)


SUMO_HOME_PREFIX = "$SUMO_HOME"


def sumo_homes() -> list[str]:
    """SUMO's data folders, in the order a ``$SUMO_HOME/...`` net is looked up: eclipse-sumo's own (its
    ``tools/`` holds example nets, several derived from OpenStreetMap), then the ``SUMO_HOME``
    environment variable (a system install; importing libsumo may also point it at the ``sumo_data``
    package, which has no ``tools/``)."""
    homes = []
    try:
        import sumo  # eclipse-sumo

        homes.append(sumo.SUMO_HOME)
    except ImportError:
        pass
    if os.environ.get("SUMO_HOME") and os.environ["SUMO_HOME"] not in homes:
        homes.append(os.environ["SUMO_HOME"])
    return homes


def resolve_in_sumo_home(parts: tuple[str, ...]) -> str:
    """The path ``parts`` under the first of :func:`sumo_homes` that has it; FileNotFoundError naming
    where it was looked for otherwise."""
    homes = sumo_homes()
    if not homes:
        raise FileNotFoundError("SUMO_HOME is not set and eclipse-sumo is not installed")
    for home in homes:
        path = os.path.join(home, *parts)
        if os.path.exists(path):
            return path
    raise FileNotFoundError(f"file not found: {os.path.join(SUMO_HOME_PREFIX, *parts)} "
                            f"(looked in {', '.join(homes)})")
