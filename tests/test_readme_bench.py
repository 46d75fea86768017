"""The README's performance tables are the committed bench JSON's (issue 15: the figures come
from ``docs/bench.json``, rendered by ``tissue_tools.bench.report.markdown_tables``)."""

import json
import pathlib

from tissue_tools.bench.report import markdown_tables

ROOT = pathlib.Path(__file__).resolve().parent.parent


def test_readme_peer_and_interactive_tables_are_the_committed_json():
    result = json.loads((ROOT / "docs" / "bench.json").read_text())
    assert result["peers"]["rows"] and result["interactive"]  # a --peers run
    readme = set((ROOT / "README.md").read_text().splitlines())
    missing = [ln for ln in markdown_tables(result).splitlines() if ln and ln not in readme]
    assert not missing, f"README lines not from docs/bench.json (regenerate them): {missing[:3]}"
