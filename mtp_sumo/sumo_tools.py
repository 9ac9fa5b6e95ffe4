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


@lru_cache(maxsize=None)
def sumo_home() -> str:
    """SUMO's data folder: ``$SUMO_HOME`` if set, else eclipse-sumo's (its ``tools/`` holds example nets,
    several derived from OpenStreetMap)."""
    if os.environ.get("SUMO_HOME"):
        return os.environ["SUMO_HOME"]
    try:
        import sumo  # eclipse-sumo

        return sumo.SUMO_HOME
    except ImportError:
        raise FileNotFoundError("SUMO_HOME is not set and eclipse-sumo is not installed") from None
