"""What a grab costs when it starts: the drag setting derived from the model at the press.

:func:`tissue.physics.drag.auto_drag_setting` on the built-in heart (16 x 16), at rest and
pulled (a drag held for a second first, so the springs near the grab are stretched), with
the local solve by a banded Cholesky (as shipped) and by a banded LU (``cholesky=False``),
side by side in one process (:func:`tissue_tools.bench.common.side_by_side`: interleaved
rounds, medians). A grab's start runs in the session's simulation thread before its first
frame, so this is also how much later that frame comes.

``python -m tissue_tools.bench.grab [--rounds R]``: JSON on stdout.
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import sys


def bench_grab(rounds: int = 7) -> dict:
    """Rows ``{"state", "solver", "ms", "cpu_ms", "stiffness"}`` (median wall and CPU ms of
    one ``auto_drag_setting`` call) and, per state, ``lu_over_cholesky``."""
    import numpy as np

    from tissue.physics import drag
    from tissue.simulation import build_simulation
    from tissue_tools.bench.common import side_by_side

    sim = build_simulation("heart")
    sim.set_playback(playing=False)
    m = sim.model
    point = m.rest[m.n // 2 + sim.shape[1] // 2].copy()
    shipped = drag._solve_local  # noqa: SLF001 - the bench swaps the solver it measures

    def setting(cholesky: bool):
        drag._solve_local = functools.partial(shipped, cholesky=cholesky)  # noqa: SLF001
        try:
            return drag.auto_drag_setting(m, sim.state, point, 1.0)
        finally:
            drag._solve_local = shipped  # noqa: SLF001

    rows, ratios = [], {}
    for state in ("rest", "pulled"):
        if state == "pulled":
            sim.begin_drag("bench", point, target=point + np.array([0.0, 0.0, 3.0]))
            for _ in range(60):
                sim.advance(1.0 / 60.0)
            sim.end_drag("bench")
        kt = {c: setting(c).stiffness for c in (True, False)}
        cpu: dict = {}
        wall = side_by_side({"cholesky": lambda: setting(True), "lu": lambda: setting(False)},
                            rounds=rounds, block_s=0.1, cpu=cpu)
        for name in ("cholesky", "lu"):
            rows.append({"state": state, "solver": name, "ms": round(1e3 * wall[name], 3),
                         "cpu_ms": round(1e3 * cpu[name], 3),
                         "stiffness": kt[name == "cholesky"]})
        ratios[state] = round(cpu["lu"] / cpu["cholesky"], 3)
    return {"rows": rows, "lu_over_cholesky_cpu": ratios, "rounds": rounds}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tissue_tools.bench.grab", description=__doc__)
    ap.add_argument("--rounds", type=int, default=7)
    a = ap.parse_args(argv)
    out = bench_grab(a.rounds)
    print(json.dumps({"command": "python -m tissue_tools.bench.grab", "load_avg": list(os.getloadavg()),
                      **out}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
