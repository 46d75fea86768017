"""The Interaction panel says what the pull is: the drag's own numbers are greyed out while
the drag is derived from the model, and the Status gives the pull's force (no browser)."""

import socket
import time

import numpy as np

from tissue.records import DragInfo
from tissue_app.server import TissueServer
from tissue_app.viewer.panel import pull_line


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _until(pred, timeout=10.0) -> bool:
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout:
        if pred():
            return True
        time.sleep(0.05)
    return False


def test_the_drag_numbers_are_disabled_while_the_drag_comes_from_the_model():
    srv = TissueServer("heart", port=_free_port()).start()
    try:
        paths = [("interaction", k) for k in ("drag_stiffness", "max_force", "radius")]
        handles = [srv.gui._handles[p] for p in paths]
        assert all(h.disabled for h in handles)  # the scene's default: from the model
        assert not srv.gui._handles[("interaction", "lift")].disabled
        srv.loop.call(lambda s: s.update_params({"interaction": {"auto": False}}))
        assert _until(lambda: not any(h.disabled for h in handles))
        srv.loop.call(lambda s: s.update_params({"interaction": {"auto": True}}))
        assert _until(lambda: all(h.disabled for h in handles))
        # a held pull: the Status gives its force and how far it moved the grabbed point
        p = srv.loop.call(lambda s: s.state.x[136].copy())
        srv.loop.call(lambda s: s.begin_drag("t", p, target=p + np.array([1.0, 0.0, 0.0])))
        assert _until(lambda: "pull: " in srv.gui.status.content, 15.0), srv.gui.status.content
        assert "fu, grabbed point moved" in srv.gui.status.content
    finally:
        srv.stop()


def test_the_pull_line_gives_force_displacement_and_spring():
    class Setting:
        stiffness, source = 470.0, "model"

    d = DragInfo(anchor=np.array([1.0, 0.0, 0.0]), target=np.array([2.0, 0.0, 0.0]),
                 force=np.array([0.0, 3.0, 4.0]), rest=np.zeros(3), setting=Setting())
    line = pull_line({"a": d})
    assert line.startswith("pull: 5 fu, grabbed point moved 1 mm, spring 470 fu/mm from the "
                           "tissue as the scene started"), line
    assert pull_line({}) == ""
