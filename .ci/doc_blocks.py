"""Run the ``python`` code blocks of the README and the docs pages, page by page.

Each page's blocks run in order as one script (a block may use what an earlier one defined), in
a scratch directory, with this checkout importable. Two HTML comments, invisible on GitHub and
in the Sphinx pages, steer it:

* ``<!-- docs-ci: skip REASON -->`` right before a block: the block is not run (for a block that
  cannot run on a CPU in seconds, such as one that reads a finished training run);
* ``<!-- docs-ci: after PAGE -->`` anywhere in a page: its blocks run after PAGE's (a path from
  the repository root), for a page that continues another's example.

The results pages (``docs/results*.md``, ``docs/results/``) only report runs and are not read.

Usage: ``python .ci/doc_blocks.py [PAGE ...]`` (default: README.md and every docs page); exits
non-zero naming the first page whose script fails. ``--list`` prints the pages and blocks only.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
BLOCK = re.compile(r"^```python[ \t]*\n(.*?)^```[ \t]*$", re.S | re.M)
SKIP = re.compile(r"<!--\s*docs-ci:\s*skip\b[^>]*-->\s*$")
AFTER = re.compile(r"<!--\s*docs-ci:\s*after\s+(\S+)\s*-->")


def default_pages() -> list[Path]:
    pages = [ROOT / "README.md"]
    for page in sorted((ROOT / "docs").rglob("*.md")):
        relative = page.relative_to(ROOT / "docs")
        if relative.parts[0].startswith(("results", "_build")):
            continue
        pages.append(page)
    return pages


def page_blocks(page: Path) -> tuple[list[str], int]:
    """The blocks of ``page`` to run, and how many it marks as skipped."""
    text = page.read_text()
    blocks, skipped = [], 0
    for match in BLOCK.finditer(text):
        if SKIP.search(text[: match.start()].rstrip() + "\n"):
            skipped += 1
        else:
            blocks.append(match.group(1))
    return blocks, skipped


def page_script(page: Path) -> tuple[str, int, int]:
    """The script of ``page`` (after the pages it continues), its block count and skip count."""
    blocks, skipped = page_blocks(page)
    if not blocks:
        return "", 0, skipped
    prelude = []
    for before in AFTER.findall(page.read_text()):
        before_blocks, _ = page_blocks(ROOT / before)
        if not before_blocks:
            raise SystemExit(
                f"error: {page.relative_to(ROOT)} continues {before}, which has no block"
            )
        prelude.extend(before_blocks)
    return "\n".join(prelude + blocks), len(blocks), skipped


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pages", nargs="*", type=Path)
    parser.add_argument("--list", action="store_true", help="list the blocks, run nothing")
    args = parser.parse_args()
    pages = [page.resolve() for page in args.pages] or default_pages()
    env = dict(
        os.environ,
        PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")])),
    )
    for page in pages:
        script, count, skipped = page_script(page)
        name = page.relative_to(ROOT)
        print(f"{name}: {count} block(s) to run, {skipped} marked skip", flush=True)
        if args.list or not count:
            continue
        with tempfile.TemporaryDirectory() as scratch:
            # in a scratch folder: MuJoCo writes MUJOCO_LOG.TXT to the working directory
            path = Path(scratch) / "blocks.py"
            path.write_text(script)
            result = subprocess.run([sys.executable, str(path)], cwd=scratch, env=env)
        if result.returncode:
            print(f"error: the code blocks of {name} failed (exit {result.returncode})")
            return result.returncode
    return 0


if __name__ == "__main__":
    sys.exit(main())
