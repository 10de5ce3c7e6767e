"""Which inputs a generated summary was computed from: a line of sha256 hashes in the summary, so a
test can tell, without recomputing anything, that a committed summary no longer matches its
committed inputs (tables.md, results/sensitivity/summary.md, results/budget/summary.md); and
whether a results.csv is still the merge of its runs' rows (`unmerged_rows`), the link before it."""
from __future__ import annotations

import collections
import hashlib
import os
import platform
import re
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent   # the checkout whose commit a result records

PREFIX = "Inputs (sha256 of the files, relative to this file's folder): "


def sha256_of(path: Path) -> str:
    """The sha256 of a file's bytes, hex."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def inputs_line(paths: list, folder: Path) -> str:
    """One markdown line naming each input file (relative to `folder`, the summary's) and its sha256."""
    parts = [f"`{Path(os.path.relpath(p, folder)).as_posix()}` {sha256_of(p)}" for p in sorted(map(Path, paths))]
    return PREFIX + "; ".join(parts) + "."


def recorded_inputs(text: str) -> dict | None:
    """{relative path: sha256} from a summary's inputs line, or None when it has none."""
    line = next((ln for ln in text.splitlines() if ln.startswith(PREFIX)), None)
    if line is None:
        return None
    return dict(re.findall(r"`([^`]+)` ([0-9a-f]{64})", line))


def stale_inputs(summary: Path) -> list | None:
    """The inputs of a summary whose file is missing or has changed since ('path: why'), [] when all
    match, None when the summary records no inputs."""
    got = recorded_inputs(Path(summary).read_text())
    if got is None:
        return None
    out = []
    for rel, digest in got.items():
        p = Path(summary).parent / rel
        if not p.exists():
            out.append(f"{rel}: missing")
        elif sha256_of(p) != digest:
            out.append(f"{rel}: changed")
    return out


def unmerged_rows(folder: Path) -> list | None:
    """How a results folder's results.csv departs from the merge of its runs' test rows
    (runs/*/episodes.csv, the baselines' included, each row once, in any order), as 'path: why';
    [] when it is that merge, None when the folder has no runs' rows.  Rows are compared as the
    lines the merge copies (experiments.merge.write_outputs), so nothing is parsed or recomputed."""
    folder = Path(folder)
    runs = sorted((folder / "runs").glob("*/episodes.csv"))
    if not runs:
        return None
    header, *rows = (folder / "results.csv").read_bytes().splitlines()
    merged, out = collections.Counter(rows), []          # each run's rows are taken out of it as they are found
    for p in runs:
        head, *own = p.read_bytes().splitlines()
        missing = 0
        for row in own:
            if merged[row]:
                merged[row] -= 1
            else:
                missing += 1
        if head != header or missing:
            out.append(f"{p.relative_to(folder).as_posix()}: " + ("other columns" if head != header else
                       f"{missing} of its {len(own)} rows not in results.csv"))
    left = sum(merged.values())
    if left:
        out.append(f"results.csv: {left} rows from no run")
    return out


def git_commit() -> str:
    """The code's git commit (with '+' if the tree has changes), or 'unknown' outside a checkout."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=REPO,
                               capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head.stdout.strip() + ("+" if dirty.stdout.strip() else "")


def committed_in(path: Path) -> str:
    """The short commit that last committed `path` (the code that made a result is the code of that
    commit or before it), or "uncommitted" when git does not know it."""
    try:
        log = subprocess.run(["git", "log", "-1", "--format=%h", "--", str(Path(path).resolve())], cwd=REPO,
                             capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        log = ""
    return log or "uncommitted"


def machine() -> dict:
    """The instruction-set path the run's arithmetic took. Float results are bit-identical only on the
    same path: numpy's SIMD kernels (sin, exp, reductions) and torch's CPU kernels differ in the last
    bits between e.g. AVX2 and AVX-512 machines, and closed-loop flight amplifies those bits (a re-test
    differs per episode, a retrain becomes another draw: docs/results.md, "Which code made which results")."""
    import numpy as np
    import torch
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as on, __cpu_baseline__, __cpu_dispatch__
        simd = [f for f in [*__cpu_baseline__, *__cpu_dispatch__] if on.get(f)]
    except ImportError:                        # a numpy without the runtime table
        simd = []
    try:
        cpu = next(ln.split(":", 1)[1].strip() for ln in open("/proc/cpuinfo") if ln.startswith("model name"))
    except (OSError, StopIteration):
        cpu = platform.processor() or platform.machine()
    return {"cpu": cpu, "numpy": np.__version__, "numpy_simd": simd,
            "torch": torch.__version__, "torch_cpu_capability": torch.backends.cpu.get_cpu_capability()}
