"""The README and docs/: short enough, their links and code references resolve, nothing listed is missing.

Names change as the code moves: a reference here that no longer imports is a page to fix, and
the failure says which page and which name.
"""

from __future__ import annotations

import importlib
import re
from pathlib import Path
from types import ModuleType

import pytest

from core.studies.scenarios import SCENARIOS
from hvslab.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ("method.md", "simulator.md", "results.md", "performance.md", "CONTRIBUTING.md", "history.md", "webapp.md")
PAGES = (README, *(ROOT / "docs" / name for name in DOCS))
README_MAX_BYTES = 12 * 1024
COMMANDS = (
    "python3 -m venv .venv && .venv/bin/pip install -c constraints.txt . && .venv/bin/hvslab serve",
    'python3 -m venv .venv && .venv/bin/pip install -c constraints.txt ".[test]" && .venv/bin/python -m pytest -q',
)
"""The README's first and third lines; `.ci/run` runs the second."""

_FENCED = re.compile(r"^```.*?^```", re.S | re.M)
_INLINE = re.compile(r"`([^`\n]+)`")
_REFERENCE = re.compile(r"(?<![\w./-])((?:core|webapp|hvslab)(?:\.[A-Za-z_]\w*)+)")
_LINK = re.compile(r"\]\(([^)\s]+)\)")


def code_references(markdown: str) -> list[str]:
    """Dotted names of project code in inline code spans (``core.x.y``), outside fenced blocks."""
    text = _FENCED.sub("", markdown)
    return sorted({ref for span in _INLINE.findall(text) for ref in _REFERENCE.findall(span)})


def resolve(dotted: str) -> object:
    """Import the longest module prefix of ``dotted`` and getattr the rest; raises if any part is missing."""
    parts = dotted.split(".")
    obj: object = importlib.import_module(parts[0])
    for i, name in enumerate(parts[1:], start=1):
        if hasattr(obj, name):
            obj = getattr(obj, name)
        elif isinstance(obj, ModuleType):
            obj = importlib.import_module(".".join(parts[: i + 1]))
        else:
            raise AttributeError(f"{'.'.join(parts[:i])} has no {name!r}")
    return obj


def _anchor(heading: str) -> str:
    """GitHub's anchor of a markdown heading."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_the_docs_pages_exist():
    missing = [p.relative_to(ROOT).as_posix() for p in PAGES if not p.is_file()]
    assert not missing, f"missing: {missing}"


def test_readme_is_short_and_starts_with_the_two_commands():
    data = README.read_bytes()
    assert len(data) <= README_MAX_BYTES, f"README.md is {len(data)} bytes, over {README_MAX_BYTES}"
    lines = data.decode("utf-8").splitlines()
    assert (lines[0], lines[2]) == COMMANDS and lines[1] == ""


def test_readme_intro_has_no_equation_numbers():
    intro = README.read_text(encoding="utf-8").split("\n## ", 1)[0]
    assert not re.search(r"\beqs?\.\s*\d", intro), "the README's first screen cites equation numbers"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_code_reference_resolves(page):
    broken = []
    for ref in code_references(page.read_text(encoding="utf-8")):
        try:
            resolve(ref)
        except (ImportError, AttributeError) as exc:
            broken.append(f"{ref} ({type(exc).__name__}: {exc})")
    assert not broken, f"{page.relative_to(ROOT)}: references that do not resolve:\n  " + "\n  ".join(broken)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.name)
def test_every_relative_link_resolves(page):
    broken = []
    for link in _LINK.findall(page.read_text(encoding="utf-8")):
        if re.match(r"[a-z]+:", link):
            continue  # http(s), mailto
        path, _, anchor = link.partition("#")
        target = (page.parent / path).resolve() if path else page
        if not target.exists():
            broken.append(link)
        elif anchor and target.suffix == ".md":
            headings = re.findall(r"^#+ (.+)$", target.read_text(encoding="utf-8"), re.M)
            if anchor not in {_anchor(h) for h in headings}:
                broken.append(link)
    assert not broken, f"{page.relative_to(ROOT)}: broken links {broken}"


def test_the_reference_checker_can_fail():
    assert code_references("`core.trial.ServoRunner.run()` and `hvslab serve`\n```\ncore.nothing\n```") == [
        "core.trial.ServoRunner.run"]
    assert resolve("core.trial.ServoRunner.run") is not None
    for bad in ("core.trial.NoSuchRunner", "core.no_such_module.x", "core.trial.ServoRunner.nothing",
                "core.servo.loop.ServoRunner"):
        with pytest.raises((ImportError, AttributeError)):
            resolve(bad)


def test_readme_lists_every_subcommand_and_scenario():
    readme = README.read_text(encoding="utf-8")
    commands = build_parser()._subparsers._group_actions[0].choices
    missing = [c for c in commands if f"`hvslab {c}" not in readme]
    assert not missing, f"subcommands missing from the README's table: {missing}"
    missing = [name for name in SCENARIOS if f"- `{name}`:" not in readme]
    assert not missing, f"scenarios missing from the README's presets: {missing}"


def test_method_maps_every_equation_of_the_paper():
    rows = re.findall(r"^\| (\d[\d, -]*) \|", (ROOT / "docs" / "method.md").read_text(encoding="utf-8"), re.M)
    covered: set[int] = set()
    for cell in rows:
        for part in cell.split(","):
            lo, _, hi = part.strip().partition("-")
            covered.update(range(int(lo), int(hi or lo) + 1))
    assert covered >= set(range(1, 29)), f"equations without a row: {sorted(set(range(1, 29)) - covered)}"
