"""A real viser server and the heart's :class:`TissueView` on a target the test makes from it,
the frames driven by hand (no simulation thread)."""

from __future__ import annotations

import contextlib

from tissue.simulation import build_simulation
from tissue.texture import load_texture
from tissue_app.runtime.loop import SimulationLoop
from tissue_app.viewer.view import TissueView
from tissue_app.viewer.viser_server import create_server
from tissue_tools.load import free_port


@contextlib.contextmanager
def heart_view(make_target):
    """``(view, target, simulation)``; ``make_target(server)`` -> the view's target."""
    server = create_server("127.0.0.1", free_port())
    sim = build_simulation("heart")
    target = make_target(server)
    view = TissueView(target, SimulationLoop(sim), load_texture())
    try:
        yield view, target, sim
    finally:
        view.close()
        server.stop()
