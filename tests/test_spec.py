"""One schema (tissue.spec): the panel's controls, the REST bodies and the model's values
all come from the scene's tables."""

import pytest
from pydantic import ValidationError

from tissue.names import ACCURACY_NAMES, INTEGRATOR_NAMES, LAW_NAMES
from tissue.physics.params import FamilyParams, VirtualParams, physics_model_params
from tissue.physics.state import DragForce
from tissue.spec import (
    PARAMS_TABLES,
    FamilySpec,
    InteractionSpec,
    PhysicsSpec,
    VirtualSpec,
    controls,
    partial_model,
)

#: the viewer's panel as app/viewer/panel.py declared it by hand before it read the schema: path,
#: label as shown, kind, (min, max, step) of a number, help line. The panel must stay the same.
PANEL = [
    ('playback.playing', 'playing', 'checkbox', None, None),
    ('playback.speed', 'speed (x real time)', 'slider', (0.0, 4.0, 0.05), None),
    ('geometry.resolution', 'refinement R', 'slider', (4, 256, 1), 'display grid R x R'),
    ('geometry.base_surface.enabled', 'base surface', 'checkbox', None, 'superpose the prior detail field'),
    ('physics.enabled', 'physics on', 'checkbox', None, None),
    ('physics.accuracy', 'accuracy', 'dropdown', None, 'fast / balanced / accurate pick the integrator, dt and substeps; manual uses the values below'),
    ('physics.integrator', 'integrator', 'dropdown', None, None),
    ('physics.dt', 'dt (s)', 'number', (1e-06, 0.1, 1e-05), None),
    ('physics.substeps', 'substeps / frame', 'slider', (1, 200, 1), None),
    ('physics.mass', 'mass / particle', 'number', (0.0001, 100.0, 0.001), None),
    ('physics.global_damping', 'global damping (1/s)', 'slider', (0.0, 50.0, 0.1), None),
    ('physics.structural.enabled', 'enabled', 'checkbox', None, None),
    ('physics.structural.k', 'k (force/mm)', 'slider', (0.0, 200.0, 0.5), 'small-strain stiffness k0'),
    ('physics.structural.c', 'c (force s/mm)', 'slider', (0.0, 2.0, 0.01), 'damping along the spring'),
    ('physics.structural.law', 'law', 'dropdown', None, 'linear f = k dl; dynamic f = (k + h|dl|) dl; exponential'),
    ('physics.structural.h', 'h', 'slider', (0.0, 200.0, 0.5), 'nonlinearity of the law'),
    ('physics.shear.enabled', 'enabled', 'checkbox', None, None),
    ('physics.shear.k', 'k (force/mm)', 'slider', (0.0, 200.0, 0.5), 'small-strain stiffness k0'),
    ('physics.shear.c', 'c (force s/mm)', 'slider', (0.0, 2.0, 0.01), 'damping along the spring'),
    ('physics.shear.law', 'law', 'dropdown', None, 'linear f = k dl; dynamic f = (k + h|dl|) dl; exponential'),
    ('physics.shear.h', 'h', 'slider', (0.0, 200.0, 0.5), 'nonlinearity of the law'),
    ('physics.bending.enabled', 'enabled', 'checkbox', None, None),
    ('physics.bending.k', 'k (force/mm)', 'slider', (0.0, 200.0, 0.5), 'small-strain stiffness k0'),
    ('physics.bending.c', 'c (force s/mm)', 'slider', (0.0, 2.0, 0.01), 'damping along the spring'),
    ('physics.bending.law', 'law', 'dropdown', None, 'linear f = k dl; dynamic f = (k + h|dl|) dl; exponential'),
    ('physics.bending.h', 'h', 'slider', (0.0, 200.0, 0.5), 'nonlinearity of the law'),
    ('physics.reinforcing.enabled', 'enabled', 'checkbox', None, None),
    ('physics.reinforcing.k', 'k (force/mm)', 'slider', (0.0, 200.0, 0.5), 'small-strain stiffness k0'),
    ('physics.reinforcing.c', 'c (force s/mm)', 'slider', (0.0, 2.0, 0.01), 'damping along the spring'),
    ('physics.reinforcing.law', 'law', 'dropdown', None, 'linear f = k dl; dynamic f = (k + h|dl|) dl; exponential'),
    ('physics.reinforcing.h', 'h', 'slider', (0.0, 200.0, 0.5), 'nonlinearity of the law'),
    ('physics.virtual.enabled', 'enabled', 'checkbox', None, None),
    ('physics.virtual.creep.0', 'creep h1 (force/mm^2)', 'slider', (0.0, 20.0, 0.01), 'f = h1 l^2 + h2 l + h3 while extending'),
    ('physics.virtual.creep.1', 'creep h2 (force/mm)', 'slider', (0.0, 20.0, 0.01), 'f = h1 l^2 + h2 l + h3 while extending'),
    ('physics.virtual.creep.2', 'creep h3 (force)', 'slider', (0.0, 20.0, 0.01), 'f = h1 l^2 + h2 l + h3 while extending'),
    ('physics.virtual.relax.0', 'relax h1 (force/mm^2)', 'slider', (0.0, 20.0, 0.01), 'f = h1 l^2 + h2 l + h3 while shortening'),
    ('physics.virtual.relax.1', 'relax h2 (force/mm)', 'slider', (0.0, 20.0, 0.01), 'f = h1 l^2 + h2 l + h3 while shortening'),
    ('physics.virtual.relax.2', 'relax h3 (force)', 'slider', (0.0, 20.0, 0.01), 'f = h1 l^2 + h2 l + h3 while shortening'),
    ('physics.virtual.c', 'c (force s/mm)', 'slider', (0.0, 2.0, 0.01), None),
    ('interaction.auto', 'drag from the model', 'checkbox', None, 'stiffness, force limit and grab radius derived from the tissue as the scene started (a softer tissue then moves further); off uses the three below'),
    ('interaction.lift', 'lift towards viewer', 'slider', (0.0, 2.0, 0.05), None),
    ('interaction.drag_stiffness', 'drag stiffness (force/mm)', 'slider', (0.0, 200.0, 0.5), None),
    ('interaction.max_force', 'force limit', 'slider', (0.1, 500.0, 0.1), None),
    ('interaction.radius', 'grab radius (mm)', 'slider', (0.0, 5.0, 0.05), None),
]
OPTIONS = {"physics.accuracy": ACCURACY_NAMES, "physics.integrator": INTEGRATOR_NAMES,
           **{f"physics.{f}.law": LAW_NAMES for f in ("structural", "shear", "bending", "reinforcing")}}


def test_the_controls_derived_from_the_schema_are_the_panel():
    got = {".".join(c.path): c for c in controls()}
    assert sorted(got) == sorted(row[0] for row in PANEL)
    for sub in ("structural", "shear", "bending", "reinforcing", "virtual"):  # folders in order
        assert [".".join(c.path) for c in controls(("physics", sub))] == [
            row[0] for row in PANEL if row[0].startswith(f"physics.{sub}.")]
    for path, text, kind, rng, hint in PANEL:
        c = got[path]
        assert (c.text, c.kind, c.help) == (text, kind, hint), path
        if rng is not None:
            assert (c.min, c.max, c.step) == rng, path
        assert c.options == tuple(OPTIONS.get(path, ())), path


def test_every_control_range_lies_within_its_field_bounds():
    for c in controls():
        if c.kind in ("checkbox", "dropdown"):
            continue
        table = PARAMS_TABLES[c.path[0]]
        for probe in (c.min, c.max):
            data = {}
            node = data
            keys = [k for k in c.path[1:] if not k.isdigit()]
            for k in keys[:-1]:
                node = node.setdefault(k, {})
            node[keys[-1]] = [probe] * 3 if c.path[-1].isdigit() else probe
            table.model_validate(data)  # the panel never offers a value the schema refuses


def test_the_patch_models_are_generated_partial_tables():
    patch = partial_model(PhysicsSpec)
    assert set(patch.model_fields) == set(PhysicsSpec.model_fields)
    assert patch.model_validate({}).model_dump(exclude_unset=True) == {}
    given = patch.model_validate({"structural": {"k": 3.0}, "tolerance": None})
    assert given.model_dump(exclude_unset=True) == {"structural": {"k": 3.0}, "tolerance": None}
    with pytest.raises(ValidationError):
        patch.model_validate({"structural": {"stiffnes": 3.0}})  # unknown keys refused
    schema = patch.model_json_schema()
    assert schema["properties"]["dt"]["maximum"] == 1.0
    assert schema["$defs"]["FamilySpecPatch"]["properties"]["k"]["minimum"] == 0.0


def test_the_model_values_are_the_tables_fields():
    import dataclasses

    fam = [f.name for f in dataclasses.fields(FamilyParams)]
    assert fam[:len(FamilySpec.model_fields)] == list(FamilySpec.model_fields)
    assert [f.name for f in dataclasses.fields(VirtualParams)] == list(VirtualSpec.model_fields)
    p = physics_model_params(PhysicsSpec())
    assert p.virtual.creep == PhysicsSpec().virtual.creep and p.mass == PhysicsSpec().mass


def test_one_set_of_drag_defaults():
    it = InteractionSpec()
    d = DragForce(indices=[0], weights=[1.0], target=[0.0, 0.0, 0.0])
    assert (d.stiffness, d.damping, d.max_force) == (it.drag_stiffness, it.drag_damping, it.max_force)


def test_the_patch_models_take_json_at_its_word():
    """A JSON body is what its schema says: 0 is not false, "1.5" not a number, true not an
    integer; an array is a tuple and 7.0 an integer (schemathesis' negative checks)."""
    from tissue.spec import PlaybackSpec

    physics, playback = partial_model(PhysicsSpec), partial_model(PlaybackSpec)
    for model, body in ((playback, {"playing": 0}), (physics, {"dt": "0.1"}),
                        (physics, {"substeps": True}), (physics, {"structural": {"enabled": 1}})):
        with pytest.raises(ValidationError):
            model.model_validate(body)
    given = physics.model_validate({"virtual": {"creep": [1, 2, 3]}, "substeps": 16.0,
                                    "lattice": [8, 8], "fixed": [0, 3], "mass": 1})
    assert given.model_dump(exclude_unset=True) == {
        "virtual": {"creep": (1.0, 2.0, 3.0)}, "substeps": 16, "lattice": (8, 8),
        "fixed": [0, 3], "mass": 1.0}
