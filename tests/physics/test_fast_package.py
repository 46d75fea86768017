"""tissue.physics.fast as a package (issue 10): one-way imports, numba optional.

* no module of tissue.physics.fast imports tissue.physics.integrators, not even inside a
  function (the dependency goes integrators -> fast);
* without numba (its import blocked in a subprocess) tissue imports, backend "auto" runs
  the NumPy reference with exactly one warning naming ``pip install numba``, and an
  explicit ``backend="numba"`` is a ParameterError saying the same.
"""

import ast
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[2]
FAST_DIR = ROOT / "tissue" / "physics" / "fast"


def _imported_modules(path):
    """Every module an import statement of ``path`` names (also imports inside functions)."""
    names = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative import: resolve against the package
                parts = ["tissue", "physics", "fast"][: 4 - node.level]
                base = ".".join(parts + ([base] if base else []))
            names += [base] + [f"{base}.{a.name}" for a in node.names]
    return names


def test_fast_package_never_imports_the_integrators():
    files = sorted(FAST_DIR.glob("*.py"))
    expected = {"__init__.py", "springs.py", "particles.py", "implicit.py", "kernel.py"}
    assert expected <= {p.name for p in files}
    offenders = [f"{p.name}: {m}" for p in files for m in _imported_modules(p)
                 if m.startswith("tissue.physics.integrators")]  # fmt: skip
    assert offenders == []
    # the check itself sees an import inside a function
    probe = ROOT / "tests" / "physics" / "test_fast_package.py"
    assert "tissue.physics.integrators" not in _imported_modules(probe)
    assert "ast" in _imported_modules(probe)


def test_fast_modules_are_small():
    sizes = {p.name: len(p.read_text().splitlines()) for p in FAST_DIR.glob("*.py")}
    assert max(sizes.values()) <= 600, sizes


def _run(code):
    env = {k: v for k, v in os.environ.items() if k != "TISSUE_BACKEND"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT,
                         timeout=600, env=env)  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.strip().splitlines()


_NO_NUMBA = r"""
import sys, warnings
sys.modules["numba"] = None  # `import numba` now raises ImportError
warnings.simplefilter("default")  # Python's default: a warning shows once per call site
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("default")
    import numpy as np
    import tissue, tissue.physics
    from tissue.errors import ParameterError
    from tissue.physics import fast
    from tissue.physics.integrators import make_integrator
    from tissue.physics.model import build_model
    from tissue.physics.params import FamilyParams, PhysicsParams, VirtualParams
    from tissue.simulation import build_simulation
    assert not fast.NUMBA_AVAILABLE
    grid = np.stack(np.meshgrid(np.arange(5.0), np.arange(5.0), indexing="ij"), -1)
    lat = np.concatenate([grid, np.zeros((5, 5, 1))], -1)
    params = PhysicsParams(families={"structural": FamilyParams(k=1.0, c=0.1)},
                           virtual=VirtualParams(enabled=False), global_damping=0.5,
                           gravity=(0.0, 0.0, -1.0))
    model = build_model(lat, params)
    backends = []
    for name in ("explicit", "symplectic", "verlet", "implicit"):
        integ = make_integrator(name, model)
        a, b = model.initial_state(), model.initial_state()
        for _ in range(5):
            integ.step(a, b, None, 1e-2)
            a, b = b, a
        assert np.isfinite(a.x).all() and a.x[model.free_index, 2].max() < 0  # gravity moved it
        backends.append(integ.backend)
    sim = build_simulation("heart")
    sim.step(3)
    backends.append(sim.integrator.backend)
    try:
        make_integrator("explicit", model, backend="numba")
        refused = ""
    except ParameterError as exc:
        refused = str(exc)
msgs = [str(w.message) for w in caught if issubclass(w.category, fast.NumbaMissingWarning)]
print(",".join(backends))
print(len(msgs))
print(msgs[0] if msgs else "")
print(refused)
"""


def test_runs_without_numba_with_one_warning():
    backends, count, message, refused = _run(_NO_NUMBA)[-4:]
    assert backends == ",".join(["numpy"] * 5)
    assert count == "1"
    assert "pip install numba" in message
    assert "not importable" in refused and "pip install numba" in refused
