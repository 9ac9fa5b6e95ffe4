"""Which TraCI mechanisms leave SUMO's car-following model in charge (docs/drivers.md prints these).

One car on the bundled cross's south approach, 0.1 s steps, vType accel 2.5, decel 4.5, maxSpeed 11:

1. a free launch from rest, per model (Krauss, IDM, EIDM): speed after 1 s;
2. a stop 78 m ahead at 11 m/s (``setStop``), cancelled after 12 s (``duration=0``), per model;
3. EIDM under a ``setMaxSpeed`` cap against a ``setSpeed`` command of the same 3 m/s;
4. a stop too close to brake for (SUMO refuses it);
5. whether ``vehicletype.setParameter("carFollowModel.treaction")`` reaches the model.

Usage: ``python benchmarks/sumo_mechanisms.py`` (a few seconds).
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import libsumo as ls  # noqa: E402

from mtp_sumo.network import resolve_intersection  # noqa: E402

INTERSECTION = resolve_intersection(None, "C")
MOVEMENT = INTERSECTION.movements[(0, 2)]
TMP = Path(tempfile.mkdtemp())


def _start(model: str, extra: str = "", depart_pos: float = 10.0, depart_speed: float = 0.0) -> None:
    (TMP / "vt.xml").write_text(
        f'<additional><vType id="t" length="5" minGap="2" carFollowModel="{model}" sigma="0" speedDev="0" '
        f'accel="2.5" decel="4.5" emergencyDecel="9" maxSpeed="11" {extra}/></additional>')
    ls.start(["sumo", "-n", str(INTERSECTION.net_file), "-a", str(TMP / "vt.xml"), "--step-length", "0.1",
              "--no-step-log", "true", "--no-warnings", "true", "--seed", "1"])
    ls.route.add("r", list(MOVEMENT.edges))
    ls.vehicle.add("v", "r", typeID="t", depart="now", departLane="0", departPos=str(depart_pos),
                   departSpeed=str(depart_speed))
    ls.simulationStep()


def _speeds(steps: int, each=None) -> list[float]:
    out = []
    for k in range(steps):
        if each is not None:
            each(k)
        ls.simulationStep()
        out.append(round(ls.vehicle.getSpeed("v"), 3))
    return out


def main() -> None:
    report: dict = {}
    stop_pos = MOVEMENT.stop_line_s - 0.5
    for model in ("Krauss", "IDM", "EIDM"):
        _start(model)
        report[f"{model}_launch_speed_at_1s"] = _speeds(10)[-1]
        ls.close()
        _start(model, depart_speed=11.0)
        ls.vehicle.setStop("v", MOVEMENT.edges[0], pos=stop_pos, laneIndex=0, duration=1e5)

        def cancel(k: int) -> None:
            if k == 120:
                ls.vehicle.setStop("v", MOVEMENT.edges[0], pos=stop_pos, laneIndex=0, duration=0)

        report[f"{model}_stop_then_cancel_speeds_every_1s"] = _speeds(160, cancel)[9::10]
        ls.close()
    _start("EIDM")
    ls.vehicle.setMaxSpeed("v", 3.0)
    report["EIDM_setMaxSpeed_3_every_0.6s"] = _speeds(60)[5::6]
    ls.close()
    _start("EIDM")
    ls.vehicle.setSpeed("v", 3.0)
    report["EIDM_setSpeed_3_every_0.6s"] = _speeds(60)[5::6]
    ls.close()
    _start("EIDM", depart_pos=70.0, depart_speed=11.0)
    try:
        ls.vehicle.setStop("v", MOVEMENT.edges[0], pos=80.0, laneIndex=0, duration=100)
        report["stop_10m_ahead_at_11mps"] = "accepted"
    except ls.TraCIException as exc:
        report["stop_10m_ahead_at_11mps"] = f"refused: {exc}"
    ls.close()
    _start("EIDM")
    ls.vehicletype.setParameter("t", "carFollowModel.treaction", "1.0")
    report["vehicle_sees_vtype_setParameter_treaction"] = ls.vehicle.getParameter("v", "carFollowModel.treaction")
    try:
        ls.vehicle.setParameter("v", "carFollowModel.treaction", "1.0")
        report["vehicle_setParameter_treaction"] = "accepted"
    except ls.TraCIException as exc:
        report["vehicle_setParameter_treaction"] = f"refused: {exc}"
    ls.close()
    for key, value in report.items():
        print(f"{key}: {value}")
    print(json.dumps(report))


if __name__ == "__main__":
    main()
