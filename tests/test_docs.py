"""The README and docs/ kept true: every relative link resolves (the file, and the heading it
names), the README links every page under docs/, and every ``$ skytow ...`` command they quote
parses with the real command line."""

from __future__ import annotations

import re
import shlex
from pathlib import Path

import pytest

from skytow.cli.main import parser

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)\s]+)\)")


def _outside_fences(text: str):
    fence = False
    for line in text.splitlines():
        if line.startswith("```"):
            fence = not fence
            continue
        if not fence:
            yield line


def _anchors(path: Path) -> set[str]:
    """GitHub's heading slugs: lower case, punctuation dropped, spaces to hyphens."""
    slugs = set()
    for line in _outside_fences(path.read_text()):
        if re.match(r"#{1,6} ", line):
            title = line.lstrip("#").strip().lower()
            slugs.add(re.sub(r"[^\w\- ]", "", title).replace(" ", "-"))
    return slugs


def _links(path: Path):
    for line in _outside_fences(path.read_text()):
        for target in LINK.findall(line):
            if not re.match(r"[a-z]+://|mailto:", target):
                yield target


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves_to_a_file_and_a_heading(page):
    broken = []
    for target in _links(page):
        file_part, _, anchor = target.partition("#")
        path = (page.parent / file_part).resolve() if file_part else page
        if not path.exists():
            broken.append(f"{target}: no file {path}")
        elif anchor and path.suffix == ".md" and anchor not in _anchors(path):
            broken.append(f"{target}: no heading #{anchor} in {path.name}")
    assert not broken, f"{page.name}: " + "; ".join(broken)


def test_the_readme_links_every_page_of_docs():
    linked = {(ROOT / target.partition("#")[0]).resolve() for target in _links(ROOT / "README.md")}
    missing = [page.name for page in PAGES[1:] if page.resolve() not in linked]
    assert not missing, f"README.md links none of docs/{missing}"


def _quoted_commands():
    for page in PAGES:
        fence = False
        for line in page.read_text().splitlines():
            if line.startswith("```"):
                fence = not fence
            elif fence and line.startswith("$ skytow "):
                command = re.split(r"\s(?:\||>|2>|&&|;)\s", line[2:])[0]
                yield pytest.param(command, id=f"{page.name}: {command[:60]}")


QUOTED = list(_quoted_commands())


def test_the_pages_quote_commands():
    assert len(QUOTED) >= 10, "the README and docs quote at least ten skytow commands"


@pytest.mark.parametrize("command", QUOTED)
def test_every_quoted_skytow_command_parses(command, capsys):
    arguments = shlex.split(command, comments=True)[1:]
    try:
        parser().parse_args(arguments)
    except SystemExit as exit:
        if exit.code not in (0, None):  # --help and --version end with 0
            raise AssertionError(f"'{command}' does not parse: {capsys.readouterr().err.strip()}") from None
