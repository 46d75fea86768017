"""A viewer's pointer drags (app/viewer/drags.py) without a server: the follow shift of a
drag's start maps its points for the whole drag, a tab that leaves or holds a drag past its
lease gets a synthetic "end", and a failing callback never reaches viser's event loop."""

import threading
import time

import numpy as np

from tissue_app.viewer.drags import PointerDrags


def _drags(shift):
    calls = []
    d = PointerDrags(threading.RLock(), lambda: shift[0],
                     lambda cid, phase, hit, ptr: calls.append((cid, phase, hit, ptr)))
    return d, calls


def test_a_drag_keeps_the_follow_shift_of_its_start():
    shift = [np.array([1.0, 0.0, 0.0])]
    d, calls = _drags(shift)
    d.forward(4, "start", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    shift[0] = np.array([5.0, 0.0, 0.0])  # the view follows the tissue on
    d.forward(4, "update", (0.0, 0.0, 0.0), (0.0, 2.0, 0.0))
    np.testing.assert_allclose(calls[-1][3], [1.0, 2.0, 0.0])  # the start's shift
    np.testing.assert_allclose(d.shift_of(4), [1.0, 0.0, 0.0])
    d.forward(4, "end", (0.0, 0.0, 0.0), (0.0, 2.0, 0.0))
    assert not d.held()
    np.testing.assert_allclose(d.shift_of(4), [5.0, 0.0, 0.0])  # no drag: the shift now
    d.forward(4, "start", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    np.testing.assert_allclose(calls[-1][2], [5.0, 0.0, 0.0])


def test_a_drag_past_its_lease_and_a_tab_that_left_are_ended():
    d, calls = _drags([np.zeros(3)])
    d.forward(1, "start", (1.0, 1.0, 1.0), (1.0, 1.0, 1.0))
    time.sleep(0.05)
    d.forward(2, "start", (2.0, 2.0, 2.0), (2.0, 2.0, 2.0))
    assert d.expire(0.03) == [1]  # 2 is fresh
    assert calls[-1][:2] == (1, "end") and d.held()
    np.testing.assert_allclose(calls[-1][3], [1.0, 1.0, 1.0])
    d.left(2)
    assert calls[-1][:2] == (2, "end") and not d.held()
    d.left(3)  # no drag: nothing
    assert d.expire(0.0) == [] and len(calls) == 4


def test_a_failing_callback_is_logged_not_raised(caplog):
    d = PointerDrags(threading.RLock(), lambda: np.zeros(3), None)
    d.callback = lambda *a: 1 / 0
    d.forward(9, "start", (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    assert d.held() and "drag callback failed" in caplog.text
