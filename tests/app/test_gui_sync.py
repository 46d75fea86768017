"""The panel (tissue_app.viewer.panel) sends one field per change and, after a change, re-sends only
the controls whose value changed (no viser server needed: the handles are stand-ins)."""

from tissue.scene import resolve_scene
from tissue.simulation import Simulation
from tissue_app.viewer.panel import TissueGui, _patch


class Handle:
    """A GUI handle that counts the values sent to it."""

    def __init__(self, value):
        self._value, self.sent = value, 0

    @property
    def value(self):
        return self._value

    @value.setter
    def value(self, v):
        self._value, self.sent = v, self.sent + 1


def _sim():
    scene = resolve_scene("heart").model_copy(deep=True)
    scene.playback.playing = False
    return Simulation(scene)


def test_a_control_posts_only_its_field():
    sim = _sim()
    assert _patch(("physics", "structural", "k"), 41.0, sim.scene) == {"physics": {"structural": {"k": 41.0}}}
    assert _patch(("physics", "virtual", "creep", "1"), 3.0, sim.scene) == {
        "physics": {"virtual": {"creep": [2.0, 3.0, 0.02]}}}


def test_after_a_change_only_the_changed_control_is_sent():
    sim = _sim()
    gui = TissueGui.__new__(TissueGui)  # the sync alone, without a server
    params = sim.params()
    gui._handles = {("physics", "structural", "k"): Handle(params["physics"]["structural"]["k"]),
                    ("physics", "dt"): Handle(params["physics"]["dt"]),
                    ("playback", "playing"): Handle(False)}
    sim.update_params({"physics": {"structural": {"k": 41.0}}})
    gui._sync(sim.params())
    sent = {path: h.sent for path, h in gui._handles.items()}
    assert sent == {("physics", "structural", "k"): 1, ("physics", "dt"): 0, ("playback", "playing"): 0}
    assert gui._handles[("physics", "structural", "k")].value == 41.0
    gui._sync(sim.params(), only=("physics", "dt"))  # a refused value is reverted: always sent
    assert gui._handles[("physics", "dt")].sent == 1
