"""The performance tables of docs/performance.md are the committed bench JSON's: the figures
come from ``docs/bench.json``, rendered by ``tissue_tools.bench.report.markdown_tables``."""

import json
import pathlib

from tissue_tools.bench.report import markdown_tables

ROOT = pathlib.Path(__file__).resolve().parent.parent


def test_the_peer_and_interactive_tables_are_the_committed_json():
    result = json.loads((ROOT / "docs" / "bench.json").read_text())
    assert result["peers"]["rows"] and result["interactive"]  # a --peers run
    page = set((ROOT / "docs" / "performance.md").read_text().splitlines())
    missing = [ln for ln in markdown_tables(result).splitlines() if ln and ln not in page]
    assert not missing, f"docs/performance.md lines not from docs/bench.json (regenerate them): {missing[:3]}"


def test_the_parameter_change_table_is_the_committed_json():
    from tissue_tools.bench.params import markdown_table

    result = json.loads((ROOT / "docs" / "bench_params.json").read_text())
    assert result["runs"]["before"] and result["runs"]["after"]  # a side-by-side run
    page = set((ROOT / "docs" / "performance.md").read_text().splitlines())
    missing = [ln for ln in markdown_table(result).splitlines() if ln and ln not in page]
    assert not missing, f"docs/performance.md lines not from docs/bench_params.json: {missing[:3]}"
