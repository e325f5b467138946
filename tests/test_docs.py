"""The documentation's Python snippets run: every ```python block of README.md and docs/*.md.

Each page's blocks run in order in one namespace (a later block may use names from an earlier
one), in a temporary directory, so files the snippets write (checkpoints, JSON) land there;
``benchmarks/data`` is linked into it so the shipped checkpoints load by their documented paths.
A block that is deliberately not runnable carries the marker line ``<!-- docs-test: skip -->``
just above its opening fence (used sparingly; the test counts them). docs/other_libraries.md is
left to tests/test_other_libraries.py, which runs its TorchRL / Tianshou snippets with the
process set-up they need; docs/research_notes.md is the record of past runs, not examples (its
code is what the pages said at the time, with the paper's full budgets).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SKIP_MARKER = "<!-- docs-test: skip -->"
NOT_RUN_HERE = {"docs/other_libraries.md": "run by tests/test_other_libraries.py",
                "docs/research_notes.md": "a record of past runs, not examples"}
PAGES = [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))
FENCE = re.compile(r"^```python[ \t]*\n(.*?)^```[ \t]*$", re.S | re.M)


def python_blocks(text: str) -> list[tuple[int, str, bool]]:
    """(line number of the opening fence, code, skipped) for each ```python block of ``text``."""
    blocks = []
    for match in FENCE.finditer(text):
        line = text.count("\n", 0, match.start()) + 1
        before = text[:match.start()].rstrip("\n").rsplit("\n", 1)[-1].strip()
        blocks.append((line, match.group(1), before == SKIP_MARKER))
    return blocks


def rel(page: Path) -> str:
    return page.relative_to(ROOT).as_posix()


RUNNABLE = [page for page in PAGES if rel(page) not in NOT_RUN_HERE
            and any(not skipped for _, _, skipped in python_blocks(page.read_text()))]


def test_extractor_finds_blocks_and_honours_the_marker():
    text = ("intro\n\n```python\nx = 1\n```\n\n" + SKIP_MARKER + "\n```python\nraise SystemExit\n```\n"
            "\n```bash\nls\n```\n\n```python\ny = x + 1\n```\n")
    blocks = python_blocks(text)
    assert [(code, skipped) for _, code, skipped in blocks] == [
        ("x = 1\n", False), ("raise SystemExit\n", True), ("y = x + 1\n", False)]
    assert blocks[0][0] == 3


def test_the_pages_have_snippets_and_few_skips():
    names = {rel(page) for page in RUNNABLE}
    for page in ("README.md", "docs/envs.md", "docs/agents.md"):
        assert page in names, f"{page} has no runnable python block"
    skipped = sum(skipped for page in PAGES for _, _, skipped in python_blocks(page.read_text()))
    assert skipped <= 3, f"{skipped} python blocks carry {SKIP_MARKER!r}: keep the snippets runnable"


@pytest.mark.parametrize("page", RUNNABLE, ids=rel)
def test_snippets_run(page: Path, tmp_path, monkeypatch):
    (tmp_path / "benchmarks").mkdir()
    (tmp_path / "benchmarks" / "data").symlink_to(ROOT / "benchmarks" / "data")
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "__docs__"}
    for line, code, skipped in python_blocks(page.read_text()):
        if not skipped:
            exec(compile(code, f"{rel(page)}:{line}", "exec"), namespace)  # noqa: S102 - the page's own examples
