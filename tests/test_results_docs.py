"""The results docs: docs/results.md stays a short index, no table is kept in two places, and
every relative link to a markdown file (README.md, docs/**/*.md) reaches its file and heading."""

from __future__ import annotations

import re
from pathlib import Path

from conftest import load_pipeline

REPO = Path(__file__).resolve().parents[1]
INDEX = REPO / "docs" / "results.md"
MAX_INDEX_LINES = 320

# Links that are known not to resolve yet, with the reason; anything else that does not is a failure.
PENDING: dict[tuple[str, str], str] = {}  # (file, link) -> why it may not resolve yet

_FENCE = re.compile(r"^\s*(```|~~~)")
_HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
_LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
_INLINE_CODE = re.compile(r"`[^`\n]*`")


def _outside_fences(text: str) -> str:
    """``text`` with the lines of fenced code blocks blanked (line numbers kept)."""
    out, in_fence = [], False
    for line in text.splitlines():
        if _FENCE.match(line):
            in_fence = not in_fence
            out.append("")
        else:
            out.append("" if in_fence else line)
    return "\n".join(out)


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lowercase, punctuation but '-' and '_' dropped, spaces to '-'."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every heading anchor of a markdown file, repeated headings numbered as GitHub does."""
    seen: dict[str, int] = {}
    out = set()
    for line in _outside_fences(path.read_text()).splitlines():
        m = _HEADING.match(line)
        if m:
            s = slug(m.group(2))
            n = seen.get(s, 0)
            seen[s] = n + 1
            out.add(s if n == 0 else f"{s}-{n}")
    return out


def _markdown_files() -> list[Path]:
    return [REPO / "README.md", *sorted((REPO / "docs").rglob("*.md"))]


def _md_links(path: Path):
    """(line, target) of every relative link to a markdown file (or to an anchor of this one)."""
    text = _INLINE_CODE.sub("", _outside_fences(path.read_text()))
    for m in _LINK.finditer(text):
        target = m.group(1)
        if re.match(r"^[a-zA-Z][a-zA-Z0-9+.-]*:", target):  # http:, mailto:, ...
            continue
        file_part = target.partition("#")[0]
        if file_part and not file_part.endswith(".md"):
            continue
        yield text.count("\n", 0, m.start()) + 1, target


def test_slug_follows_github():
    assert slug("caliterra, DRKF v2") == "caliterra-drkf-v2"
    assert slug("Default builds (real pairs only)") == "default-builds-real-pairs-only"
    assert slug("RANSAC's own trial count") == "ransacs-own-trial-count"
    assert slug("Steered matching (--matcher mutual-nn-steered)") == "steered-matching---matcher-mutual-nn-steered"
    assert slug("Hloc formats and import: a.b/c") == "hloc-formats-and-import-abc"


def test_results_index_is_short():
    n = len(INDEX.read_text().splitlines())
    assert n <= MAX_INDEX_LINES, f"docs/results.md has {n} lines; full tables go to docs/results/*.md"


def test_no_table_in_two_places():
    check = load_pipeline("check_results_tables")
    where: dict[str, list[str]] = {}
    for path in check.results_files(REPO):
        for table in check.markdown_tables(path.read_text()):
            where.setdefault(check.comparable(table), []).append(str(path.relative_to(REPO)))
    assert where, "no tables found"
    twice = {t.splitlines()[0]: files for t, files in where.items() if len(files) > 1}
    assert not twice, f"tables kept in more than one place: {twice}"


def test_markdown_links_resolve():
    problems = []
    cache: dict[Path, set[str]] = {}
    for path in _markdown_files():
        rel = str(path.relative_to(REPO))
        for line, target in _md_links(path):
            if (rel, target) in PENDING:
                continue
            file_part, _, anchor = target.partition("#")
            dest = (path.parent / file_part).resolve() if file_part else path
            if not dest.is_file():
                problems.append(f"{rel}:{line}: {target}: no such file")
                continue
            if anchor:
                if dest not in cache:
                    cache[dest] = anchors(dest)
                if anchor not in cache[dest]:
                    problems.append(f"{rel}:{line}: {target}: no heading with that anchor")
    assert not problems, "\n".join(problems)
