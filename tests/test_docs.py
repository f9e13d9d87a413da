"""The documentation holds together: every relative link in README.md and docs/*.md names a file that
exists (and a heading of it, for a `#fragment`), every docs/ page is linked from the README, the README
stays a short entrance, and the plugin example in docs/grading.md is the file the tests run."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
README_MAX_LINES = 250

LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
FENCE = re.compile(r"^\s*(```|~~~)")
CODE_SPAN = re.compile(r"`+[^`]*`+")
HEADING = re.compile(r"^#{1,6}\s+(.*?)\s*#*\s*$")
SCHEME = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")


def prose_lines(text: str) -> list[tuple[int, str]]:
    """(line number, line) outside fenced code blocks: a link or heading inside one is not one."""
    lines, fenced = [], False
    for number, line in enumerate(text.splitlines(), 1):
        if FENCE.match(line):
            fenced = not fenced
        elif not fenced:
            lines.append((number, line))
    return lines


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", heading).lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """The anchors GitHub gives the headings of a Markdown file (repeats get -1, -2, ...)."""
    seen: dict[str, int] = {}
    found = set()
    for _, line in prose_lines(path.read_text(encoding="utf-8")):
        match = HEADING.match(line)
        if match:
            base = slug(match.group(1))
            count = seen.get(base, 0)
            seen[base] = count + 1
            found.add(base if count == 0 else f"{base}-{count}")
    return found


def links(path: Path) -> list[tuple[int, str]]:
    """(line number, target) of every link of a Markdown file, code excluded."""
    return [(number, match.group(1)) for number, line in prose_lines(path.read_text(encoding="utf-8"))
            for match in LINK.finditer(CODE_SPAN.sub("", line))]


def broken_links(path: Path) -> list[str]:
    """Each relative link of `path` whose file, or heading, does not exist, with the reason."""
    broken = []
    for number, target in links(path):
        if SCHEME.match(target):
            continue                                    # http(s):, mailto: ...: not checked offline
        name, _, fragment = target.partition("#")
        where = (path.parent / name).resolve() if name else path
        if not where.exists():
            broken.append(f"{path.name}:{number}: {target} (no such file)")
        elif fragment and (where.suffix != ".md" or fragment not in anchors(where)):
            broken.append(f"{path.name}:{number}: {target} (no heading #{fragment} in {where.name})")
    return broken


@pytest.mark.parametrize("path", [README, *DOCS], ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_relative_link_resolves(path):
    assert broken_links(path) == []


def test_every_docs_page_is_linked_from_the_readme():
    linked = {(README.parent / target.partition("#")[0]).resolve() for _, target in links(README)}
    assert [p.name for p in DOCS if p.resolve() not in linked] == []


def test_readme_is_a_short_entrance():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= README_MAX_LINES
    assert lines[2:6] == ["```sh", "make reproduce   # rebuild the paper's tables and figures (the main job)",
                          "make test        # run the test suite", "```"]


def test_the_checker_finds_missing_files_and_headings(tmp_path):
    (tmp_path / "other.md").write_text("# Other page\n\n## A heading: `code`, too\n\n## Twice\n\n## Twice\n",
                                       encoding="utf-8")
    (tmp_path / "page.md").write_text(
        "# Page\n\n"
        "[fine](other.md) [fine](other.md#a-heading-code-too) [fine](#page) [fine](other.md#twice-1)\n"
        "[web](https://example.org/missing.md) `[in code](nowhere.md)`\n"
        "```\n[in a block](nowhere.md)\n```\n"
        "[gone](missing.md)\n"
        "[no heading](other.md#not-there) [no third](other.md#twice-2)\n", encoding="utf-8")
    assert broken_links(tmp_path / "page.md") == [
        "page.md:8: missing.md (no such file)",
        "page.md:9: other.md#not-there (no heading #not-there in other.md)",
        "page.md:9: other.md#twice-2 (no heading #twice-2 in other.md)"]


def python_block(page: str, marker: str) -> str:
    blocks = re.findall(r"```python\n(.*?)```", (ROOT / "docs" / page).read_text(encoding="utf-8"), flags=re.S)
    return next(block for block in blocks if marker in block)


@pytest.mark.parametrize("marker, path", [("MAX_TOKENS", "tests/fixtures/grade/example_planner.py"),
                                          ("class RulePlanner", "examples/rule_planner.py")])
def test_the_students_example_plugins_are_the_files_the_tests_run(marker, path):
    source = (ROOT / path).read_text(encoding="utf-8")
    assert source.split('"""\n', 1)[1] == python_block("students.md", marker)
