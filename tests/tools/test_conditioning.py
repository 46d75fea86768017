"""The conditioning measurement (tissue_tools.conditioning) supports MAX_SINGLE_PATCH_DEGREE and
docs/conditioning.md shows what it measures."""

import pathlib
import re

from tissue.geometry.operators import MAX_SINGLE_PATCH_DEGREE
from tissue_tools.conditioning import format_table, measure_conditioning

DOC = pathlib.Path(__file__).resolve().parents[2] / "docs" / "conditioning.md"


def test_measurement_supports_the_chosen_degree():
    d = MAX_SINGLE_PATCH_DEGREE
    rows = measure_conditioning(range(2, 10), samples=2001, noise_draws=20)
    by_degree = {r["degree"]: r for r in rows}
    conds = [r["cond"] for r in rows]
    assert all(b > a for a, b in zip(conds, conds[1:], strict=False))  # grows with degree
    assert conds[-1] > 100 * conds[0]
    for k in range(2, d + 1):  # trusted: no overshoot, small noise gain
        assert by_degree[k]["runge_overshoot_pct"] < 1.0
        assert by_degree[k]["bump_overshoot_pct"] < 1.0
        assert by_degree[k]["lebesgue"] < 2.0
    nxt = by_degree[d + 1]  # first untrusted degree: overshoot > 10 %, piecewise much better
    assert nxt["runge_overshoot_pct"] > 10 and nxt["bump_overshoot_pct"] > 10
    assert nxt["cr_bump_overshoot_pct"] < nxt["bump_overshoot_pct"] / 5
    assert all(r["cr_lebesgue"] < 1.3 for r in rows)


def test_docs_table_is_the_measurement():
    """The table in docs/conditioning.md is what ``python -m tissue_tools.conditioning`` prints."""
    table = re.search(r"```\n(.*?)\n```", DOC.read_text(), re.S).group(1)
    assert format_table(measure_conditioning()) == table
