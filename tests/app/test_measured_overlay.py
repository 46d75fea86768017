"""The viewer overlays a scene's measurement points (issue 14; no browser needed)."""

import pathlib
import socket
import time

import numpy as np

from tissue.calibration.measurement import load_measurement, measured_points
from tissue_app.server import TissueServer

E2 = pathlib.Path(__file__).resolve().parents[2] / "examples" / "calibration"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_measured_points_follow_the_current_loads():
    meas = load_measurement(E2 / "e2_measurement.json")
    first = measured_points(meas, {4: (0.0, 10.0, 20.0)})
    assert first.shape == (5, 3)
    second = measured_points(meas, {1: [0.0, -10.0, 10.0]})
    assert np.allclose(second, [p for p in meas.cases[1].positions if p is not None])
    assert np.allclose(measured_points(meas, {}), first)  # no match: the first case


def test_overlay_toggle_shows_the_measured_points():
    srv = TissueServer(str(E2 / "e2.toml"), port=_free_port()).start()
    try:
        assert "measured" in srv.gui.overlays
        srv.gui.overlays["measured"] = True
        t0 = time.perf_counter()
        while "measured" not in srv.viewer.overlays._points_handles and time.perf_counter() - t0 < 10:
            time.sleep(0.05)
        h = srv.viewer.overlays._points_handles["measured"]
        meas = load_measurement(E2 / "e2_measurement.json")
        assert np.allclose(h.points, measured_points(meas, {4: (0, 10, 20)}), atol=1e-5)
        assert h.visible
        srv.gui.overlays["measured"] = False
        time.sleep(0.3)
        assert not h.visible
    finally:
        srv.stop()
