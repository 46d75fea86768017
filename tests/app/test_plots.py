"""The live plots' data (app/viewer/plots.py): wall-time window, engineering units, branches."""

import numpy as np
import pytest

from tissue_app.viewer.plots import (
    RELEASE_S,
    WINDOW_S,
    PlotHistory,
    axis_top,
    engineering_exponent,
    scaled_label,
)


@pytest.mark.parametrize(("vmax", "exp"), [(0.0, 0), (2.5, 0), (999.0, 0), (1000.0, 3),
                                           (1.2e-3, -3), (4e-7, -9), (3e-5, -6)])
def test_engineering_exponent_brings_the_max_into_1_to_1000(vmax, exp):
    e = engineering_exponent(np.array([0.0, vmax]))
    assert e == exp and e % 3 == 0
    if vmax:
        assert 1.0 <= vmax / 10.0**e < 1000.0


@pytest.mark.parametrize(("vmax", "top"), [(0.5, 1.0), (0.95, 1.0), (0.97, 2.0), (1.7, 2.0),
                                           (3.0, 5.0), (4.7e-3, 5e-3), (780.0, 1000.0),
                                           (20.0, 50.0)])
def test_axis_top_is_a_round_number_just_over_the_data(vmax, top):
    assert axis_top(np.array([0.0, vmax])) == pytest.approx(top)


def test_axis_top_follows_the_data_up_and_down_with_some_hysteresis():
    top = axis_top(np.array([4.7e-3]))  # the first samples of a pull
    top = axis_top(np.array([1.7]), top)  # the pull grows: the range grows with it
    assert top == pytest.approx(2.0)
    assert axis_top(np.array([0.9]), top) == top  # still fills the range: kept
    assert axis_top(np.array([0.2]), top) == pytest.approx(0.5)  # much smaller: shrinks
    assert axis_top(np.array([]), 2.0) == 2.0 and axis_top(np.array([np.nan])) == 1.0


def test_engineering_exponent_keeps_its_value_near_a_boundary():
    assert engineering_exponent(np.array([0.9e-3]), current=-3) == -3  # no flapping
    assert engineering_exponent(np.array([0.9e-3]), current=None) == -6
    assert scaled_label("E", "fu mm", -6) == "E (1e-6 fu mm)"
    # an empty (all-zero) chart drops its factor: "fu", not the last drag's "1e-6 fu"
    assert engineering_exponent(np.zeros(5), current=-6) == 0
    assert scaled_label("|F|", "fu", 0) == "|F| (fu)"


def test_time_series_is_a_rolling_wall_time_window():
    h = PlotHistory()
    for k in range(200):  # 20 s at 10 samples/s
        h.add(100.0 + 0.1 * k, residual=1.0, kinetic_energy=2.0)
    t, res, ke = h.series(now=100.0 + 19.9)
    assert t[-1] == pytest.approx(0.0) and t[0] >= -WINDOW_S - 1e-9
    assert np.all(np.diff(t) > 0) and len(t) == len(res) == len(ke) <= 101


def test_force_displacement_has_loading_and_unloading_branches():
    h = PlotHistory()
    rest = np.zeros((4, 3))
    pos = np.zeros((4, 3))
    for k in range(11):  # pull out to 1 mm with a force rising to 10
        pos[2] = (0.0, 0.0, 0.1 * k)
        h.track(float(k), ("drag", "a"), 2, 1.0 * k, pos, rest)
    for k in range(9, 4, -1):  # ease back to 0.5 mm
        pos[2] = (0.0, 0.0, 0.1 * k)
        h.track(20.0 - k, ("drag", "a"), 2, 0.8 * k, pos, rest)
    x, up, down = h.fd.branches()
    assert np.all(np.diff(x) >= 0) and x.max() == pytest.approx(1.0)
    assert up.max() == pytest.approx(10.0) and np.interp(0.5, x, up) == pytest.approx(5.0)
    assert np.interp(0.5, x, down) == pytest.approx(4.0)  # unloading lies below loading
    # released: followed with force 0 for RELEASE_S, then frozen
    pos[2] = (0.0, 0.0, 0.2)
    h.track(30.0, None, -1, 0.0, pos, rest)
    n = len(h.fd.samples)
    assert h.fd.samples[-1] == (pytest.approx(0.2), 0.0, False)
    h.track(31.0 + RELEASE_S, None, -1, 0.0, pos, rest)
    assert len(h.fd.samples) == n
    # a new drag starts a new record
    h.track(40.0, ("drag", "b"), 1, 3.0, pos, rest)
    assert len(h.fd.samples) == 1 and h.fd.particle == 1


def test_no_samples_give_zero_finite_data():
    x, up, down = PlotHistory().fd.branches()
    assert all(np.isfinite(a).all() and len(a) == 1 for a in (x, up, down))


def test_a_record_outliving_its_scene_is_dropped_not_indexed():
    """A load on particle 300 of a 20 x 20 scene, released, then a 16 x 16 scene: the next
    frames must not index particle 300 (it raised IndexError in the GUI's frame loop)."""
    h = PlotHistory()
    big = np.zeros((400, 3))
    h.track(0.0, ("load", 300), 300, 1.0, big + 0.1, big)
    assert h.fd.particle == 300 and len(h.fd.samples) == 1
    small = np.zeros((256, 3))
    for k in range(6):
        h.track(0.1 * (k + 1), None, -1, 0.0, small, small)
    assert h.fd.key is None and len(h.fd.samples) == 0
    h.track(1.0, ("load", 17), 17, 2.0, small + 0.2, small)  # a new record starts cleanly
    assert h.fd.particle == 17 and len(h.fd.samples) == 1


class _Chart:
    """A uPlot handle stand-in: counts the data sent."""

    def __init__(self):
        self.sent = []

    @property
    def data(self):
        return self.sent[-1]

    @data.setter
    def data(self, value):
        self.sent.append(value)


def test_a_chart_that_would_draw_the_same_is_not_sent_again(monkeypatch):
    """A tissue at rest: residual and energy 0 across the whole window, a force record
    that does not change: the panel sends each chart once, not 5 times a second per tab;
    the first non-zero value, or a new record, is sent at once."""
    from tissue_app.viewer import panel
    from tissue_app.viewer.panel import TissueGui

    monkeypatch.setattr(panel, "put_gui_prop", lambda h, prop, value: setattr(h, prop, value))

    gui = TissueGui.__new__(TissueGui)  # the chart logic alone, without a server
    gui._drawn = {}  # noqa: SLF001
    chart, t = _Chart(), np.linspace(-WINDOW_S, 0.0, 50)
    for _ in range(5):
        gui._set_data(chart, "plot_ke", (t, np.zeros(50)), flat=True)  # noqa: SLF001
    assert len(chart.sent) == 1
    y = np.zeros(50)
    y[-1] = 1e-3
    gui._set_data(chart, "plot_ke", (t, y), flat=False)  # noqa: SLF001
    gui._set_data(chart, "plot_ke", (t, np.zeros(50)), flat=True)  # noqa: SLF001
    assert len(chart.sent) == 3, "leaving the flat line and coming back are both drawn"
    fd = _Chart()
    rec = (np.array([0.0, 0.1]), np.array([0.0, 2.0]), np.array([np.nan, np.nan]))
    gui._set_data(fd, "fd", rec)  # noqa: SLF001
    gui._set_data(fd, "fd", tuple(a.copy() for a in rec))  # noqa: SLF001
    assert len(fd.sent) == 1
    gui._set_data(fd, "fd", (np.array([0.0, 0.2]), rec[1], rec[2]))  # noqa: SLF001
    assert len(fd.sent) == 2
