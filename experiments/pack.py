"""Finished studies packed: one file per grid (or per rung) in place of one file per run.

A results folder is written one file per run (experiments.store), so that a stopped command resumes
where it was.  Once the folder is finished, its per-run files hold nothing its merged files do not:
results.csv is every runs/<run>/episodes.csv one after the other and curves.csv every curve.csv
(experiments.merge.write_outputs).  Packing a grid keeps those two, writes runs.json (per run: its
meta.json, where its lines lie in results.csv and curves.csv, and the actor it borrows from another
grid by path and sha256, instead of a copy) and removes the per-run files, except the actors the
grid owns (runs/<run>/actor.pt stays, so any clone re-tests them).  A rung of the fidelity study packs
its runs/<grid>__<run>.csv into one runs.csv with a leading `run` column.

    python -m experiments.pack results/paper --actors-from results/paper20    # pack a finished grid
    python -m experiments.pack --unpack results/paper                          # runs/ back, to resume or extend it
    python -m experiments.pack results/fidelity/nominal                        # pack a fidelity rung

Before it removes a file, `pack_grid` / `pack_rung` unpack what they wrote into a temporary folder and
compare it byte for byte with every file they replace (refusing if one differs); `problems` checks a
packed folder against itself (the test suite runs it on every committed one).
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import checkpoints
from experiments import files, provenance

PACK_FORMAT = "uavtrack packed runs 1"
INDEX, RUNG_ROWS = "runs.json", "runs.csv"
JSON_FILES = ("meta.json",)                          # kept in runs.json as JSON (it round-trips byte for byte)
KEPT = ("tuned_pd.json",)                            # stays in runs/baselines/: what store.read_tuned_pd reads
ROW_FILES = {"episodes.csv": "results.csv", "curve.csv": "curves.csv"}    # per-run file -> the merged one


def lines_of(path: Path) -> list:
    """A file's lines as bytes, each with its line ending (csv writes \\r\\n)."""
    return Path(path).read_bytes().splitlines(keepends=True)


def is_packed(folder) -> bool:
    return (Path(folder) / INDEX).is_file()


def refuse_packed(folder, what: str) -> None:
    """One UsageError when a command would write into (or adopt from) a packed folder."""
    if is_packed(folder):
        raise files.UsageError(f"{what}{folder} is packed ({INDEX}): `python -m experiments.pack --unpack {folder}` "
                               "restores its runs/ to resume or extend it")


def json_text(obj) -> bytes:
    return json.dumps(obj, indent=1).encode()                  # what files.write_json writes


# --------------------------------------------------------------------------- a grid

def block(merged: list, own: list, prefix: bytes, start: int, where: Path) -> list:
    """[a, b): where a run's data lines (`own`, without their header) lie in `merged`'s data lines, each
    preceded there by `prefix`; searched from `start` (the merge keeps the runs' order)."""
    want = [prefix + ln for ln in own]
    for a in [start, *range(len(merged))]:
        if merged[a:a + len(want)] == want:
            return [a, a + len(want)]
    raise files.UsageError(f"{where}'s rows are not a block of the merged file: merge the grid again before packing")


def grid_index(folder: Path, actors_from: Path | None) -> tuple:
    """(runs.json's content, the files it replaces) of a finished grid folder."""
    for f in ROW_FILES.values():
        if not (folder / f).is_file():
            raise files.UsageError(f"{folder} has no {f}: merge its runs first (run_experiments.py reruns only merge)")
    merged = {f: lines_of(folder / f) for f in ROW_FILES.values()}
    runs, replaced, nxt = {}, [], {f: 0 for f in ROW_FILES.values()}
    for d in sorted(p for p in (folder / "runs").iterdir() if p.is_dir()):
        entry = {}
        for p in sorted(d.iterdir()):
            if p.name in JSON_FILES:
                obj = json.loads(p.read_bytes())
                if json_text(obj) != p.read_bytes():
                    raise files.UsageError(f"{p} is not as files.write_json writes it: it cannot be packed")
                entry[p.name] = obj
            elif p.name in ROW_FILES:
                head, *own = lines_of(p)
                into = ROW_FILES[p.name]
                prefix = b"" if p.name == "episodes.csv" else f"{d.name},".encode()
                if merged[into][0] != (b"run," if prefix else b"") + head:
                    raise files.UsageError(f"{p} has other columns than {folder / into}")
                a, b = block(merged[into][1:], own, prefix, nxt[into], p)
                entry[p.name], nxt[into] = [a, b], b
            elif p.name == checkpoints.ACTOR_FILE:
                src = actors_from / "runs" / d.name / p.name if actors_from else None
                if src is None or not src.is_file() or src.read_bytes() != p.read_bytes():
                    continue                                   # an actor of its own: it stays
                entry[p.name] = {"from": Path(os.path.relpath(src, folder)).as_posix(),
                                 "sha256": provenance.sha256_of(p)}
            elif p.name in KEPT:
                continue
            else:
                raise files.UsageError(f"{p}: a file packing does not know (only {', '.join(JSON_FILES)}, "
                                       f"{', '.join(ROW_FILES)}, {', '.join(KEPT)} and actor.pt)")
            replaced.append(p)
        runs[d.name] = entry
    return {"format": PACK_FORMAT, "runs": runs}, replaced


def unpack_runs(folder: Path, index: dict, dest: Path, actors: bool = True) -> None:
    """Write runs/<run>/ of a packed grid under `dest` (actors=False: not the borrowed actors)."""
    merged = {f: lines_of(folder / f) for f in ROW_FILES.values()}       # header first: data line i is [i + 1]
    for name, entry in index["runs"].items():
        d = dest / "runs" / name
        d.mkdir(parents=True, exist_ok=True)
        for f, value in entry.items():
            if f in JSON_FILES:
                (d / f).write_bytes(json_text(value))
            elif f in ROW_FILES:
                lines = merged[ROW_FILES[f]]
                cut = len(f"{name},") if f == "curve.csv" else 0
                head = lines[0][len(b"run,"):] if cut else lines[0]
                (d / f).write_bytes(head + b"".join(ln[cut:] for ln in lines[value[0] + 1:value[1] + 1]))
            elif actors:
                src = folder / value["from"]
                if provenance.sha256_of(src) != value["sha256"]:
                    raise files.UsageError(f"{src} is not the actor {name} borrowed (sha256 differs)")
                shutil.copyfile(src, d / f)


def check_same(replaced: list, root: Path, tmp: Path) -> None:
    """Every replaced file (borrowed actors aside) is byte for byte its unpacked twin."""
    for p in replaced:
        twin = tmp / p.relative_to(root)
        if p.name != checkpoints.ACTOR_FILE and (not twin.exists() or twin.read_bytes() != p.read_bytes()):
            raise files.UsageError(f"{p} would not unpack byte for byte: nothing packed")


def pack_grid(folder, actors_from=None) -> int:
    """Pack a finished grid; the number of files it removes."""
    folder = files.results_folder(folder, "")
    refuse_packed(folder, "")
    index, replaced = grid_index(folder, Path(actors_from) if actors_from else None)
    with tempfile.TemporaryDirectory() as tmp:
        unpack_runs(folder, index, Path(tmp), actors=False)
        check_same(replaced, folder, Path(tmp))
    files.write_json(folder / INDEX, index)
    for p in replaced:
        p.unlink()
    for d in (folder / "runs").iterdir():
        if d.is_dir() and not any(d.iterdir()):
            d.rmdir()
    return len(replaced)


def unpack_grid(folder) -> None:
    folder = Path(folder)
    if not is_packed(folder):
        raise files.UsageError(f"{folder} is not packed (it has no {INDEX})")
    unpack_runs(folder, json.loads((folder / INDEX).read_text()), folder)
    (folder / INDEX).unlink()


# --------------------------------------------------------------------------- a fidelity rung

def split_rung(lines: list) -> dict:
    """{run file stem: its lines, header first} from runs.csv's lines."""
    head, *data = lines
    out = {}
    for ln in data:
        stem, row = ln.split(b",", 1)
        out.setdefault(stem.decode(), [head[len(b"run,"):]]).append(row)
    return out


def rung_files(d: Path) -> dict:
    """{run file stem (<grid>__<run>): its lines, header first} of a rung, runs.csv's and runs/*.csv's
    in name order; a run in both is refused (it would weigh double)."""
    out = split_rung(lines_of(d / RUNG_ROWS)) if (d / RUNG_ROWS).exists() else {}
    for p in sorted((d / "runs").glob("*.csv")) if (d / "runs").is_dir() else ():
        if p.stem in out:
            raise files.UsageError(f"{p} is also in {d / RUNG_ROWS}: delete one")
        out[p.stem] = lines_of(p)
    return dict(sorted(out.items()))


def pack_rung(d) -> int:
    """Merge a rung's runs/*.csv into runs.csv (with what it already holds); the number of files removed."""
    d = Path(d)
    loose = sorted((d / "runs").glob("*.csv")) if (d / "runs").is_dir() else []
    if not loose:
        if (d / "runs").is_dir() and not any((d / "runs").iterdir()):
            (d / "runs").rmdir()                       # left by a study that found nothing left to re-test
        return 0
    stems = rung_files(d)
    header = b"run," + next(iter(stems.values()))[0]
    if any(b"run," + lines[0] != header for lines in stems.values()):
        raise files.UsageError(f"{d}: its run files have other columns")
    body = [header] + [f"{stem},".encode() + ln for stem, lines in stems.items() for ln in lines[1:]]
    if split_rung(b"".join(body).splitlines(keepends=True)) != stems:
        raise files.UsageError(f"{d}: its run files would not unpack byte for byte: nothing packed")
    files.atomic_write(d / RUNG_ROWS, lambda tmp: Path(tmp).write_bytes(b"".join(body)))
    for p in loose:
        p.unlink()
    (d / "runs").rmdir()
    return len(loose)


def unpack_rung(d) -> None:
    d = Path(d)
    if not (d / RUNG_ROWS).exists():
        raise files.UsageError(f"{d} is not packed (it has no {RUNG_ROWS})")
    stems = rung_files(d)
    (d / "runs").mkdir(exist_ok=True)
    for stem, lines in stems.items():
        if not (d / "runs" / f"{stem}.csv").exists():
            (d / "runs" / f"{stem}.csv").write_bytes(b"".join(lines))
    (d / RUNG_ROWS).unlink()


# --------------------------------------------------------------------------- reading either layout

def run_rows(folder) -> dict:
    """{run name: its episodes.csv rows as dicts} of a results folder's finished runs (baselines
    included), packed or not."""
    folder = files.results_folder(folder, "")
    if not is_packed(folder):
        return {p.parent.name: files.read_rows(p) for p in sorted(folder.glob("runs/*/episodes.csv"))}
    rows = files.read_rows(folder / "results.csv")
    runs = json.loads((folder / INDEX).read_text())["runs"]
    return {name: rows[slice(*e["episodes.csv"])] for name, e in sorted(runs.items()) if "episodes.csv" in e}


def run_metas(folder) -> dict:
    """{run name: its meta.json} of a results folder's runs, packed or not."""
    folder = Path(folder)
    if is_packed(folder):
        return {name: e["meta.json"] for name, e in json.loads((folder / INDEX).read_text())["runs"].items()
                if "meta.json" in e}
    return {p.parent.name: json.loads(p.read_text()) for p in sorted(folder.glob("runs/*/meta.json"))}


# --------------------------------------------------------------------------- checks

def problems(folder) -> list:
    """How a packed grid departs from its runs.json ('what: why'), [] when it does not: every line of
    results.csv and curves.csv in exactly one run's block, each block's rows that run's (its agent,
    training and seed), every borrowed actor there with its sha256."""
    folder = Path(folder)
    index = json.loads((folder / INDEX).read_text())
    out = [] if index.get("format") == PACK_FORMAT else [f"{INDEX}: format {index.get('format')!r}"]
    merged = {name: lines_of(folder / name) for name in ROW_FILES.values()}
    for f, merged_name in ROW_FILES.items():
        n = len(merged[merged_name]) - 1
        blocks = sorted(tuple(e[f]) for e in index["runs"].values() if f in e)
        edges = [0] + [x for ab in blocks for x in ab] + [n]
        if any(edges[i] != edges[i + 1] for i in range(0, len(edges), 2)):
            out.append(f"{merged_name}: its {n} rows are not the runs' blocks one after the other")
    # the leading columns as written (agent, training, seed; run): names of ours, never quoted
    rows = [tuple(ln.decode().split(",", 3)[:3]) for ln in merged["results.csv"][1:]]
    curves = [ln.decode().split(",", 1)[0] for ln in merged["curves.csv"][1:]]
    for name, e in index["runs"].items():
        a, b = e.get("episodes.csv", (0, 0))
        labels = set(rows[a:b])
        if name != "baselines" and labels != {tuple(map(str, checkpoints.parse_run_name(name)[:3]))}:
            out.append(f"{name}: its rows in results.csv are {sorted(labels)}")
        a, b = e.get("curve.csv", (0, 0))
        if set(curves[a:b]) - {name}:
            out.append(f"{name}: its lines in curves.csv are another run's")
        actor = e.get(checkpoints.ACTOR_FILE)
        if actor and not ((folder / actor["from"]).is_file()
                          and provenance.sha256_of(folder / actor["from"]) == actor["sha256"]):
            out.append(f"{name}: its actor {actor['from']} is missing or changed")
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("folders", nargs="+", help="finished results folders (holding runs/) or fidelity rungs")
    p.add_argument("--actors-from", metavar="DIR", help="the grid whose actors this one borrowed (--checkpoints-from)")
    p.add_argument("--unpack", action="store_true", help="restore runs/ (and the borrowed actors)")
    a = p.parse_args(argv)

    def body():
        for f in map(Path, a.folders):
            rung = (f / "baselines.csv").exists()
            if a.unpack:
                unpack_rung(f) if rung else unpack_grid(f)
                print(f"{f}: unpacked")
            else:
                n = pack_rung(f) if rung else pack_grid(f, a.actors_from)
                print(f"{f}: {n} files packed")
    return files.run_command(body)


if __name__ == "__main__":
    sys.exit(main())
