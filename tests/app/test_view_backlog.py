"""A tab that is behind (its messages still waiting in viser's buffer) gets no new frame
published: the waiting one is sent instead (viser keeps only the latest update of a node), so
the work of a frame it would never see is not spent; a frame that changes what the tab is
built from (new parameters) is published all the same, and the tab catches up once it drains.
A real viser server and view, the frames driven by hand."""

from __future__ import annotations

import numpy as np
import pytest
from views import heart_view


class _Target:
    """The viser server as a tab target whose backlog the test sets."""

    def __init__(self, server) -> None:
        self._server = server
        self.scene, self.gui = server.scene, server.gui
        self.initial_camera = server.initial_camera
        self.behind = False

    def __getattr__(self, name):
        return getattr(self._server, name)

    def backlogged(self) -> bool:
        return self.behind


@pytest.fixture
def view():
    with heart_view(_Target) as out:
        yield out


def test_a_tab_that_is_behind_gets_no_new_frame_until_it_drains(view):
    v, target, sim = view
    sent = v.viewer.n_updates
    v.on_frame(sim.advance(1 / 30))
    assert v.viewer.n_updates == sent + 1  # the beat moved: published
    target.behind = True
    for _ in range(5):
        v.on_frame(sim.advance(1 / 30))
    assert v.viewer.n_updates == sent + 1 and v.skipped == 5
    sim.update_params({"physics": {"shear": {"k": 7.0}}})  # new parameters: always published
    v.on_frame(sim.advance(1 / 30))
    assert v.viewer.n_updates == sent + 2 and v.skipped == 5
    target.behind = False  # drained: the latest frame goes out
    info = sim.advance(1 / 30)
    v.on_frame(info)
    assert v.viewer.n_updates == sent + 3
    np.testing.assert_allclose(v.viewer.vertices, info.vertices.astype(np.float32))
