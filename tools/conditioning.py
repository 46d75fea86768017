"""The conditioning measurement that decides ``MAX_SINGLE_PATCH_DEGREE`` (docs/conditioning.md).

``python -m tissue_tools.conditioning [--samples N] [--noise-draws K]`` prints the table of
docs/conditioning.md; :func:`measure_conditioning` returns its rows. 1-D, degree d = count - 1,
uniform nodes on [0, 1]; the 2-D tensor product squares the Lebesgue constant.
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from tissue.geometry.bernstein import collocation_matrix, uniform_nodes
from tissue.geometry.operators import catmull_rom_matrix, lagrange_matrix

__all__ = ["measure_conditioning", "format_table", "main"]


def measure_conditioning(degrees=range(2, 16), samples: int = 20001, noise_draws: int = 200):
    """Measure single-patch conditioning against degree (docs/conditioning.md).

    Returns a list of dicts (JSON-serialisable), one per degree, with keys
    ``degree, cond, lebesgue, runge_overshoot_pct, runge_max_err,
    bump_overshoot_pct, noise_gain, smooth_max_err`` and the same with the prefix
    ``cr_`` for the piecewise (Catmull-Rom) operator on the same nodes. Deterministic (seeded noise).
    """
    t = np.linspace(0.0, 1.0, samples)

    def runge(x):
        return 1.0 / (1.0 + 25.0 * (2.0 * x - 1.0) ** 2)

    def bump(x):
        return np.exp(-(((x - 0.5) / 0.2) ** 2))

    def smooth(x):
        return np.sin(2.0 * np.pi * x) + 0.5 * np.cos(3.0 * x)

    def overshoot(p, lo, hi):
        return 100.0 * max(0.0, float(p.max()) - hi, lo - float(p.min())) / (hi - lo)

    rng = np.random.default_rng(12345)
    rows = []
    for d in degrees:
        count = d + 1
        nodes = uniform_nodes(count)
        noise = rng.standard_normal((noise_draws, count))
        entry = {"degree": int(d), "cond": float(np.linalg.cond(collocation_matrix(count)))}
        for prefix, op in (("", lagrange_matrix(count, t)), ("cr_", catmull_rom_matrix(count, t))):
            pr = op @ runge(nodes)
            pb = op @ bump(nodes)
            pn = noise @ op.T
            entry[prefix + "lebesgue"] = float(np.abs(op).sum(axis=1).max())
            entry[prefix + "runge_overshoot_pct"] = overshoot(pr, 1.0 / 26.0, 1.0)
            entry[prefix + "runge_max_err"] = float(np.abs(pr - runge(t)).max())
            entry[prefix + "bump_overshoot_pct"] = overshoot(pb, float(bump(0.0)), 1.0)
            entry[prefix + "noise_gain"] = float(np.abs(pn).max(axis=1).mean())
            entry[prefix + "smooth_max_err"] = float(np.abs(op @ smooth(nodes) - smooth(t)).max())
        rows.append(entry)
    return rows



def format_table(rows: list[dict]) -> str:
    """The rows of :func:`measure_conditioning` as the fixed-width table of docs/conditioning.md."""

    head = ("deg      cond    Leb  Leb^2  runge%  rungeErr  bump%  noise  smoothErr | CR: Leb  runge%  "
            "rungeErr  bump%  noise  smoothErr")
    lines = [head]
    for r in rows:
        left = f"{r['degree']:3d} {r['cond']:9.3g} {r['lebesgue']:6.2f} {r['lebesgue'] ** 2:6.3g}"
        parts = []
        for p in ("", "cr_"):
            parts.append(f"{r[p + 'runge_overshoot_pct']:7.1f} {r[p + 'runge_max_err']:9.3f} "
                         f"{r[p + 'bump_overshoot_pct']:6.1f} {r[p + 'noise_gain']:6.2f} "
                         f"{r[p + 'smooth_max_err']:10.1e}")
        lines.append(f"{left} {parts[0]} | {r['cr_lebesgue']:7.2f} {parts[1]}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m tissue_tools.conditioning",
                                     description=__doc__.split("\n")[0])
    parser.add_argument("--max-degree", type=int, default=15)
    parser.add_argument("--samples", type=int, default=20001)
    parser.add_argument("--noise-draws", type=int, default=200)
    args = parser.parse_args(argv)
    rows = measure_conditioning(range(2, args.max_degree + 1), args.samples, args.noise_draws)
    if not all(math.isfinite(v) for r in rows for v in r.values()):
        raise SystemExit("conditioning: a non-finite value (should not happen)")
    print(format_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
