"""Live sumo-gui overlays: each control step, the controller's planner draws its plan (for MTPnav:
a polyline per agent per predicted mode, shaded by probability, the chosen mode highlighted), and
optionally every step is saved as a PNG frame."""

from __future__ import annotations

from pathlib import Path


class GuiViewer:
    """The ``on_step`` hook of :func:`mtp_sumo.rollout.run_trial` for gui runs."""

    def __init__(self, screenshot_dir: Path | None = None, trial: int = 0):
        self.screenshot_dir = Path(screenshot_dir) if screenshot_dir else None
        self.trial = trial
        self.frame = 0
        self._framed = False
        if self.screenshot_dir:
            self.screenshot_dir.mkdir(parents=True, exist_ok=True)

    def __call__(self, session, states, controller) -> None:
        if not self._framed:
            session.show_area()
            self._framed = True
        lines = controller.planner.overlay() if controller is not None else []
        if controller is not None and states.get("ego") is not None and states["ego"].controlled_by == "driver":
            lines = []  # handed back: nothing planned any more
        session.draw_polylines(lines)
        if self.screenshot_dir:
            session.screenshot(self.screenshot_dir / f"trial{self.trial:03d}_frame{self.frame:04d}.png")
        self.frame += 1
