"""``python -m tissue_tools.bench.params --before PYTHON``: the side-by-side rows' structure
(fresh processes under both interpreters; no timing assertions)."""

import sys

from tissue_tools.bench.params import side_by_side


def test_side_by_side_pairs_what_each_trees_clients_send():
    res = side_by_side(sys.executable, sizes=(8,), alternations=1, rounds=1, seconds=0.3,
                       log=lambda _m: None)
    assert len(res["runs"]["before"]) == len(res["runs"]["after"]) == 1
    rows = {(r["measure"], r.get("accuracy"), r["before_variant"]): r for r in res["rows"]}
    assert set(rows) == {("patch", "manual", "full"), ("patch", "balanced", "full"),
                         ("patch", "manual", "field"), ("patch", "balanced", "field"),
                         ("slider", None, "full"), ("slider", None, "none")}
    patch = rows[("patch", "manual", "full")]
    assert patch["after_variant"] == "field" and patch["median_ms"]["after"] > 0
    assert patch["median_ms"]["ratio"] == patch["median_ms"]["before"] / patch["median_ms"]["after"]
    slider = rows[("slider", None, "full")]["frame_ms_median"]
    assert slider["before"] > 0 and slider["after"] > 0
