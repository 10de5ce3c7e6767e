"""Does this machine reproduce the committed runs? Compare the test rows of the runs two results folders
have in common: how many rows are byte-identical, and how far each run's per-scenario median moves.

Results are bit-identical only on the same instruction-set path (provenance.machine, in every meta.json):
numpy's and torch's CPU kernels round differently on AVX2 and AVX-512 machines, and closed-loop flight
amplifies the last bits. Re-test committed actors here, then compare:

    python run_experiments.py --agent all --training F FM --seed 14 15 16 17 18 19 --test-episodes 128 \\
        --checkpoints-from results/paper20 --out /tmp/here --no-report
    python -m experiments.reproduce results/paper20 /tmp/here

The same comparison of a retrained run (no --checkpoints-from) says whether training reproduced.
"""
from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

from experiments import files, pack


def compare(committed: Path, here: Path) -> dict:
    """Per scenario over the runs both folders hold: rows, byte-identical rows, and the relative shift
    (here − committed) / committed of each run's median E_y and E_z (its largest |shift| and the runs)."""
    a, b = pack.run_rows(committed), pack.run_rows(here)
    common = sorted(set(a) & set(b))
    if not common:
        raise files.UsageError(f"{committed} and {here} have no finished run in common")
    out = {}
    for name in common:
        if len(a[name]) != len(b[name]):
            raise files.UsageError(f"{name}: {len(a[name])} test rows in {committed}, {len(b[name])} in {here} "
                                   "(test both on the same number of episodes)")
        for scenario in dict.fromkeys(r["scenario"] for r in a[name]):
            ra = [r for r in a[name] if r["scenario"] == scenario]
            rb = [r for r in b[name] if r["scenario"] == scenario]
            s = out.setdefault(scenario, {"runs": 0, "rows": 0, "identical": 0, "shifts": []})
            s["runs"] += 1
            s["rows"] += len(ra)
            s["identical"] += sum(x == y for x, y in zip(ra, rb))
            for axis in ("E_y", "E_z"):
                m_a = statistics.median(float(r[axis]) for r in ra)
                m_b = statistics.median(float(r[axis]) for r in rb)
                s["shifts"].append((m_b - m_a) / m_a)
    return {"runs": common, "scenarios": out}


def machines(folder: Path, runs: list) -> dict:
    """{machine description: number of runs} from the runs' meta.json ('not recorded' before it was)."""
    seen, metas = {}, pack.run_metas(folder)
    for name in runs:
        m = metas[name].get("machine")
        key = (f"{m['cpu']}, numpy {m['numpy']} {'+'.join(m['numpy_simd'])}, torch {m['torch_cpu_capability']}"
               if m else "not recorded")
        seen[key] = seen.get(key, 0) + 1
    return seen


def render(result: dict, committed: Path, here: Path) -> str:
    lines = [f"{len(result['runs'])} runs in common between {committed} and {here}.", "",
             "| scenario | runs | rows | byte-identical rows | largest shift of a run's median | "
             "medians (E_y, E_z) shifted by more than 1 % |", "|---|---|---|---|---|---|"]
    for scenario, s in result["scenarios"].items():
        big = sum(abs(x) > 0.01 for x in s["shifts"])
        lines.append(f"| {scenario} | {s['runs']} | {s['rows']} | {s['identical']} ({s['identical'] / s['rows']:.0%}) "
                     f"| {max(map(abs, s['shifts'])):.2%} | {big} of {len(s['shifts'])} |")
    lines.append("")
    for folder in (committed, here):
        lines.append(f"Machines of {folder}: " + "; ".join(f"{k} ({v})" for k, v in machines(folder, result["runs"]).items()))
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m experiments.reproduce", description=__doc__.split("\n\n")[0])
    p.add_argument("committed", type=Path, help="the results folder the runs were committed in")
    p.add_argument("here", type=Path, help="the same runs re-tested (or retrained) on this machine")
    a = p.parse_args(argv)
    return files.run_command(lambda: print(render(compare(a.committed, a.here), a.committed, a.here)))


if __name__ == "__main__":
    sys.exit(main())
