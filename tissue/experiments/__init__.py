"""The article's experiments (SPEC section 3), one module each.

Each module ``tissue.experiments.eN`` provides ``run(**options) -> dict`` (a
JSON-serialisable result) and, where the article has a figure,
``plot(result, path)``. Their parameters live in
``tissue/scenes/experiments/eN.toml``. Run one with
``tissue experiment EN --json [--plot FILE.png]``; without ``--json`` the CLI
prints the module's ``summary(result)``: a short table (what was measured, the
article's claim, whether it holds) built with :func:`claim_table`.
"""

import importlib
from types import ModuleType

from tissue.errors import ParameterError

EXPERIMENTS: dict[str, str] = {
    "E1": "tissue.experiments.e1",
    "E2": "tissue.experiments.e2",
    "E3": "tissue.experiments.e3",
    "E4": "tissue.experiments.e4",
    "E5": "tissue.experiments.e5",
    "E6": "tissue.experiments.e6",
    "E7": "tissue.experiments.e7",
}


def load_experiment(name: str) -> ModuleType:
    """Return the module of experiment ``name`` (``"E1"`` .. ``"E7"``, case-insensitive)."""
    key = name.strip().upper()
    if key not in EXPERIMENTS:
        raise ParameterError(
            f"unknown experiment {name!r}: expected one of {', '.join(EXPERIMENTS)}"
        )
    return importlib.import_module(EXPERIMENTS[key])


def claim_table(title: str, rows: list[tuple[str, str, bool | None]]) -> str:
    """A plain-text table for the CLI: one row per (measured, claim, holds).

    ``holds`` is True / False, or None where the experiment only reports a figure."""
    verdict = {True: "holds", False: "does NOT hold", None: "-"}
    w0 = max(len("measured"), *(len(r[0]) for r in rows))
    w1 = max(len("claim"), *(len(r[1]) for r in rows))
    lines = [title, f"  {'measured':<{w0}}  {'claim':<{w1}}  verdict",
             f"  {'-' * w0}  {'-' * w1}  -------"]
    lines += [f"  {m:<{w0}}  {c:<{w1}}  {verdict[h]}" for m, c, h in rows]
    return "\n".join(lines)
