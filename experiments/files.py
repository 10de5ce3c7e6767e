"""The files and the command face every study shares: writes that are atomic (a temporary name, then
a rename, so no half-written file is ever read as complete), the test rows' schema, JSON gains, and
UsageError, the one-line refusal a command exits 2 with."""
from __future__ import annotations

import csv
import json
import os
import sys
from pathlib import Path

import paper_tests

RESULT_FIELDS = paper_tests.FIELDS           # the columns of episodes.csv and results.csv


class UsageError(Exception):
    """Bad input or an unusable stored run: reported as one line and exit code 2."""


def run_command(body, errors: tuple = ()) -> int:
    """A command's exit status: run `body()`; a UsageError (or one of `errors`) becomes one line
    'error: ...' on stderr and status 2, else 0."""
    try:
        body()
    except (UsageError, *errors) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def gains(cls, values: dict):
    """A gains dataclass (uavtrack.PDGains, baselines.PIDGains) from its JSON dict: lists back to tuples."""
    return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in values.items()})


def results_folder(folder, what: str) -> Path:
    """`folder` as a Path, refused with one clear error unless it is a results folder (holds runs/)."""
    if not (Path(folder) / "runs").is_dir():
        raise UsageError(f"{what}{folder} has no runs/ folder: give a results folder")
    return Path(folder)


def atomic_write(path: Path, write) -> None:
    """Write via `write(tmp_path)` to a temporary sibling, then rename into place."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}{path.suffix}")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:                      # interrupted or failed: no temporary file is left behind
        tmp.unlink(missing_ok=True)


def write_csv(path: Path, rows: list, fields: list) -> None:
    def w(tmp):
        with open(tmp, "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=fields)
            writer.writeheader()
            writer.writerows(rows)
    atomic_write(path, w)


def write_json(path: Path, obj) -> None:
    atomic_write(path, lambda tmp: Path(tmp).write_text(json.dumps(obj, indent=1)))


def read_csv(path: Path) -> list:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def read_rows(path: Path) -> list:
    """Test rows (episodes.csv or results.csv), refused if their columns are not RESULT_FIELDS."""
    return checked_rows(read_csv(path), path, f"delete {path.parent} or use another --out")


def checked_rows(rows: list, where, fix: str) -> list:
    """Test rows read from `where`, refused (naming `fix`) if their columns are not RESULT_FIELDS."""
    if not rows or list(rows[0]) != RESULT_FIELDS:
        raise UsageError(f"{where} was written by an incompatible version of uavtrack (columns "
                         f"{list(rows[0]) if rows else 'none'}): {fix}")
    return rows


def check_unique_episodes(rows: list, where) -> None:
    """Refuse rows in which a test episode appears twice: it would weigh double in every statistic."""
    seen = set()
    for r in rows:
        key = tuple(str(r[k]) for k in ("agent", "training", "seed", "scenario", "episode"))
        if key in seen:
            raise UsageError(f"{where}: test episode {'/'.join(key)} (agent/training/seed/scenario/episode) "
                             "appears twice: each run must be merged once")
        seen.add(key)


def n_test_episodes(rows: list) -> int:
    """Test episodes per scenario in the rows of one run (or of one baseline)."""
    first = rows[0]["agent"]
    return sum(r["scenario"] == "fixed" and r["agent"] == first for r in rows)
