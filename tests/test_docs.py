"""The python code blocks of README.md and docs/*.md run as written.

Every fenced block opened by ```python is executed, each in a fresh namespace, with the repository
root as the working directory and one torch thread (`torch.set_num_threads(1)`), so a block may read
only what a fresh clone has (the committed results/, not results/tables.md, which the main job
writes). Other blocks (```bash, plain ```) are not executed.

Skipped:
  * a block marked long: the nearest non-blank line above its opening fence is the HTML comment
    `<!-- not run: long -->` (invisible on the rendered page; e.g. the full-budget training examples
    of docs/gym.md). Mark a block so only when it cannot run in a few seconds.
  * a block that imports an optional extra of requirements-real.txt (cv2, pupil_apriltags, PyFlyt,
    pybullet) when that extra is not importable.

The whole file runs in a few seconds; keep each block short and fast.
"""
from __future__ import annotations

import ast
import importlib.util
import re
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LONG_MARKER = "<!-- not run: long -->"
EXTRAS = ("cv2", "pupil_apriltags", "PyFlyt", "pybullet")
FENCE = re.compile(r"^(\s*)```(\S*)\s*$")


def code_blocks(text: str) -> list[dict]:
    """Every fenced block of a markdown text: its language, first code line (1-based), code and
    whether the nearest non-blank line above its opening fence is the long marker."""
    lines, blocks, i = text.split("\n"), [], 0
    while i < len(lines):
        m = FENCE.match(lines[i])
        if not m:
            i += 1
            continue
        indent, lang, start = m.group(1), m.group(2), i
        j = i + 1
        while j < len(lines) and lines[j].strip() != "```":
            j += 1
        above = next((lines[k].strip() for k in range(start - 1, -1, -1) if lines[k].strip()), "")
        code = "\n".join(line[len(indent):] if line.startswith(indent) else line for line in lines[start + 1:j])
        blocks.append({"lang": lang, "line": start + 2, "code": code + "\n", "long": above == LONG_MARKER})
        i = j + 1
    return blocks


def python_blocks() -> list:
    return [pytest.param(path, b, id=f"{path.relative_to(ROOT)}:{b['line']}")
            for path in DOCS for b in code_blocks(path.read_text()) if b["lang"] == "python"]


def imported_modules(code: str) -> set:
    names = set()
    for node in ast.walk(ast.parse(code)):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("path, block", python_blocks())
def test_docs_python_block_runs_as_written(path, block, monkeypatch):
    if block["long"]:
        pytest.skip(f"marked {LONG_MARKER}")
    missing = [m for m in sorted(imported_modules(block["code"]) & set(EXTRAS)) if importlib.util.find_spec(m) is None]
    if missing:
        pytest.skip(f"needs the optional extras (requirements-real.txt): {', '.join(missing)}")
    monkeypatch.chdir(ROOT)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        exec(compile(block["code"], f"{path.relative_to(ROOT)}:{block['line']}", "exec"), {"__name__": "__docs__"})
    finally:
        torch.set_num_threads(threads)


def test_docs_blocks_are_found_and_the_long_marker_is_read():
    blocks = [b for p in DOCS for b in code_blocks(p.read_text()) if b["lang"] == "python"]
    readme = [b for b in code_blocks((ROOT / "README.md").read_text()) if b["lang"] == "python"]
    assert len(readme) >= 3 and not any(b["long"] for b in readme)        # the README's examples all run
    assert any(b["long"] for b in blocks) and not all(b["long"] for b in blocks)
    text = "intro\n\n" + LONG_MARKER + "\n\n```python\nraise SystemExit\n```\n\n```python\nx = 1\n```\n" \
           "```bash\nexit 1\n```\n"
    assert [(b["lang"], b["long"], b["line"], b["code"]) for b in code_blocks(text)] == [
        ("python", True, 6, "raise SystemExit\n"), ("python", False, 10, "x = 1\n"), ("bash", False, 13, "exit 1\n")]


def test_docs_extras_are_recognised_by_their_imports():
    assert imported_modules("import cv2, numpy as np\nfrom PyFlyt.core import Aviary\nfrom . import x\n") == \
        {"cv2", "numpy", "PyFlyt"}


def test_readme_stays_under_350_lines():
    assert len((ROOT / "README.md").read_text().splitlines()) < 350
