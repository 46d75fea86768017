"""The README and the pages in docs/ stay short, linked and true to the code.

- the README is a user's page: under 250 lines;
- every relative link and picture in README.md and docs/**/*.md names a file that exists
  (and a ``#heading`` in a Markdown file names one of its headings);
- the README's usage table lists exactly the options each ``tissue`` command has;
- docs/classroom.md's capacity tables are what ``tissue load --sweep`` prints for the
  committed docs/capacity*.json (``tissue_tools.capacity.table_row``).
"""

import json
import pathlib
import re

import pytest

ROOT = pathlib.Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").rglob("*.md"))]
MAX_README_LINES = 250

LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def _prose(text: str) -> str:
    """The text outside fenced code blocks and inline code spans (where brackets are code)."""
    text = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    return re.sub(r"`[^`\n]*`", "", text)


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def _anchors(page: pathlib.Path) -> set[str]:
    return {_slug(m.group(1).replace("`", ""))
            for m in re.finditer(r"^#+ (.*)$", re.sub(r"^```.*?^```", "", page.read_text(),
                                                      flags=re.S | re.M), re.M)}


def test_the_readme_stays_under_250_lines():
    n = len(README.read_text().splitlines())
    assert n <= MAX_README_LINES, f"README.md has {n} lines: move the detail to a page in docs/"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_points_to_an_existing_file(page):
    broken = []
    for target in LINK.findall(_prose(page.read_text())):
        if re.match(r"[a-z]+:", target):  # http://, https://, mailto:
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            broken.append(f"{target}: no such file")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            broken.append(f"{target}: no heading #{anchor} in {dest.name}")
    assert not broken, f"{page.relative_to(ROOT)}: {broken}"


def _parser_options() -> dict[str, set[str]]:
    import argparse

    from tissue_app.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    return {name: {opt for a in p._actions if a.help != argparse.SUPPRESS
                   for opt in a.option_strings if opt.startswith("--") and opt != "--help"}
            for name, p in sub.choices.items()}


def _readme_usage() -> dict[str, set[str]]:
    usage: dict[str, set[str]] = {}
    for line in README.read_text().splitlines():
        m = re.match(r"\| `tissue ([a-z]+)", line)
        if m:
            usage.setdefault(m.group(1), set()).update(re.findall(r"--[a-z][a-z0-9-]*", line))
    return usage


def test_the_readme_usage_table_lists_every_option_of_every_command():
    cli, readme = _parser_options(), _readme_usage()
    assert sorted(readme) == sorted(cli), "commands in the README's usage table"
    for name, options in cli.items():
        assert not options - readme[name], f"tissue {name}: not in the README: {options - readme[name]}"
        assert not readme[name] - options, f"tissue {name}: no such option: {readme[name] - options}"


def test_the_classroom_capacity_tables_are_the_committed_json():
    from tissue_tools.capacity import TABLE_HEAD, table_row

    page = set((ROOT / "docs" / "classroom.md").read_text().splitlines())
    for name in ("capacity.json", "capacity_workers.json"):
        runs = json.loads((ROOT / "docs" / name).read_text())["runs"]
        assert runs
        lines = [*TABLE_HEAD.splitlines(), *(table_row(r) for r in runs)]
        missing = [ln for ln in lines if ln not in page]
        assert not missing, f"docs/classroom.md lines not from docs/{name} (regenerate): {missing[:3]}"
    from tissue_tools.capacity import ROLE_TABLE_HEAD, role_row

    for name in ("capacity_watch.json", "capacity_lattice.json", "capacity_backlog.json",
                 "capacity_lazy.json", "capacity_vertex.json", "capacity_pinned.json",
                 "capacity_front.json", "capacity_substeps.json", "capacity_login.json",
                 "capacity_relay.json", "capacity_frame_cost.json",
                 "capacity_direct_hop.json", "capacity_pointer_charts.json",
                 "capacity_read_outs.json"):
        runs = json.loads((ROOT / "docs" / name).read_text())["runs"]
        lines = [*ROLE_TABLE_HEAD.splitlines(), *(role_row(r, r["variant"]) for r in runs)]
        missing = [ln for ln in lines if ln not in page]
        assert runs and not missing, f"docs/classroom.md not from docs/{name}: {missing[:3]}"
    beat = json.loads((ROOT / "docs" / "capacity_page_beat.json").read_text())
    runs = beat["runs"] + beat["sweep"]
    lines = [*ROLE_TABLE_HEAD.splitlines(), *(role_row(r, r["variant"]) for r in runs)]
    missing = [ln for ln in lines if ln not in page]
    assert runs and not missing, f"docs/classroom.md not from docs/capacity_page_beat.json: {missing[:3]}"
    from tissue_tools.capacity import LOGIN_TABLE_HEAD, login_row

    login = json.loads((ROOT / "docs" / "capacity_login.json").read_text())["login"]
    lines = [*LOGIN_TABLE_HEAD.splitlines(), *(login_row(r, r["variant"]) for r in login)]
    missing = [ln for ln in lines if ln not in page]
    assert login and not missing, f"docs/classroom.md not from docs/capacity_login.json: {missing[:3]}"
