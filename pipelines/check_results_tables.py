"""Check that every table of an earlier docs/results.md is still in the results docs, once::

    python pipelines/check_results_tables.py                # against HEAD's docs/results.md
    python pipelines/check_results_tables.py --ref 018d407  # once the split is committed: the commit before it

Reads the old page with ``git show REF:docs/results.md``, takes every markdown table of it (a
block of consecutive lines starting with ``|`` whose second line is a separator row such as
``|---|---:|``, outside code fences; whitespace normalised) and counts where each occurs in
docs/results.md and docs/results/*.md now. Link targets inside a table are not compared (a
table moved to another file may need ``#anchor`` to become ``FILE.md#anchor``); the count of
tables whose links changed is printed. Prints the counts; exits 1 when an old table is
missing or occurs more than once (2 when git cannot show the old page). Tables that are new (summaries) are listed, not an error.
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
OLD_PATH = "docs/results.md"
_FENCE = re.compile(r"^\s*(```|~~~)")
_LINK_TARGET = re.compile(r"\]\([^)]*\)")
_SEPARATOR = re.compile(r"\|(:?-+:?\|)*:?-+:?\|?")  # matched with the spaces removed


def _normalise(line: str) -> str:
    return " ".join(line.split())


def markdown_tables(text: str) -> list[str]:
    """Every markdown table of ``text``, each as its lines with whitespace normalised."""
    out: list[str] = []
    block: list[str] = []
    in_fence = False

    def flush() -> None:
        if len(block) >= 2 and _SEPARATOR.fullmatch(block[1].replace(" ", "")):
            out.append("\n".join(block))
        block.clear()

    for line in text.splitlines():
        if _FENCE.match(line):
            flush()
            in_fence = not in_fence
            continue
        stripped = line.strip()
        if not in_fence and stripped.startswith("|"):
            block.append(_normalise(stripped))
        else:
            flush()
    flush()
    return out


def comparable(table: str) -> str:
    """``table`` with the targets of its markdown links left out: ``[text](target)`` -> ``[text]``."""
    return _LINK_TARGET.sub("]", table)


def results_files(repo: Path = REPO) -> list[Path]:
    """docs/results.md and every docs/results/*.md."""
    return [repo / "docs" / "results.md", *sorted((repo / "docs" / "results").glob("*.md"))]


def _label(table: str) -> str:
    head = table.splitlines()[0]
    return head if len(head) <= 100 else head[:97] + "..."


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("::")[0])
    parser.add_argument("--ref", default="HEAD", help="git ref of the old docs/results.md (default HEAD)")
    args = parser.parse_args(argv)

    shown = subprocess.run(["git", "show", f"{args.ref}:{OLD_PATH}"], cwd=REPO,
                           capture_output=True, text=True)
    if shown.returncode:
        print(f"git show {args.ref}:{OLD_PATH} failed: {shown.stderr.strip()}", file=sys.stderr)
        return 2
    old_text = shown.stdout
    old_tables = markdown_tables(old_text)

    where: dict[str, list[str]] = defaultdict(list)  # comparable table -> files holding it
    exact: set[str] = set()
    files = results_files()
    for path in files:
        if path.exists():
            for table in markdown_tables(path.read_text()):
                where[comparable(table)].append(str(path.relative_to(REPO)))
                exact.add(table)

    old = [comparable(t) for t in old_tables]
    old_set = set(old)
    missing = [t for t in old if not where.get(t)]
    duplicated = [t for t in dict.fromkeys(old) if len(where.get(t, [])) > 1]
    repeated_in_old = len(old) - len(old_set)
    new = [t for t in where if t not in old_set]
    relinked = sum(1 for t, c in zip(old_tables, old) if where.get(c) and t not in exact)

    print(f"{args.ref}:{OLD_PATH}: {len(old)} tables ({repeated_in_old} repeated there)")
    print(f"now: {sum(len(v) for v in where.values())} tables in {sum(p.exists() for p in files)} files")
    print(f"old tables found exactly once: {sum(len(where.get(t, [])) == 1 for t in old_set)}"
          f" ({relinked} with a link target changed)")
    print(f"missing: {len(missing)}, more than once: {len(duplicated)}, new (not in {args.ref}): {len(new)}")
    for t in missing:
        print(f"  MISSING     {_label(t)}")
    for t in duplicated:
        print(f"  DUPLICATED  {', '.join(where[t])}: {_label(t)}")
    for t in new:
        print(f"  new         {', '.join(where[t])}: {_label(t)}")
    return 1 if missing or duplicated else 0


if __name__ == "__main__":
    sys.exit(main())
