"""The range study's held-out rows judged (decision 33): one verdicts.Cells a world, the claims of an arm
against each rival ("the arm has less error than ..."), each judged once by the grid's rule
(experiments.verdicts.judge), and the cells a summary reads off them."""
from __future__ import annotations

import numpy as np

import scenarios as sc
from experiments import claims, verdicts
from experiments.range_design import ARMS, FROZEN


def less_claim(a: tuple, b: tuple, scenario: str, axis: str, words: str) -> claims.Claim:
    """Ours (decision 33): "a has less error than b (`words`)" on one scenario and axis; a, b (label, training)."""
    return claims.Claim(f"{a[0]} has less {axis.upper()} error than {words} on the {scenario} test", "(ours) decision 33",
                        "less", ((*a, scenario, axis), (*b, scenario, axis)), ours=True)


def claims_of(arm: str) -> list:
    """The range agent against each rival, per scenario and axis: "`arm` has less error than ..."."""
    rivals = {"PID-range": "the PID tuned over the range", "PD-range": "the PD tuned over the range",
              "PID-ceiling": "the PID tuned in the world (the ceiling)", f"{FROZEN}-frozen": "the frozen agent"}
    out = []
    for rival, words in rivals.items():
        for scenario in sc.SCENARIOS:
            for axis in ("y", "z"):
                t = ARMS[arm][0] if arm in ARMS else "F"
                rt = "F" if rival.endswith("-frozen") else t          # the frozen agent is MLAE-F
                out.append(less_claim((arm, t), (rival, rt), scenario, axis, words))
    return out


class Judged:
    """The held-out worlds' rows (each world's file read once) and the claims judged on them, each once: one
    verdicts.Cells a world, shared by every arm (its bootstrap's draws are fixed by their purpose, not by the
    order of the calls), and one set of verdicts a world and arm."""

    def __init__(self, rows_of: dict):
        self.rows_of, self._cells, self._verdicts = rows_of, {}, {}

    def cells(self, world: str) -> verdicts.Cells:
        if world not in self._cells:
            self._cells[world] = verdicts.Cells(self.rows_of[world])
        return self._cells[world]

    def verdicts(self, world: str, arm: str) -> dict:
        """{(rival, scenario, axis): Verdict or None} of the arm's claims in the world."""
        if (world, arm) not in self._verdicts:
            cells = self.cells(world)
            self._verdicts[(world, arm)] = {(c.args[1][0], c.args[0][2], c.args[0][3]): verdicts.judge(cells, c)
                                            for c in claims_of(arm)}
        return self._verdicts[(world, arm)]


def cell_median(rows: list, label: str, scenario: str, axis: str) -> float | None:
    """The grid's cell: median over seeds of each seed's median test error (cm)."""
    per_seed = {}
    for r in rows:
        if r["agent"] == label and r["scenario"] == scenario:
            per_seed.setdefault(r["seed"], []).append(float(r[f"E_{axis}"]))
    return float(np.median([np.median(v) for v in per_seed.values()])) if per_seed else None


SYMBOL = {"holds": "H", "does not hold": "✗", "equivalent": "≈", "inconclusive": "?"}



def scenario_wins(v: dict, rival: str) -> list:
    """The scenarios where the claim against `rival` holds on both axes (Y and Z)."""
    return [s for s in sc.SCENARIOS if all(v[(rival, s, a)] is not None and v[(rival, s, a)].verdict == "holds"
                                           for a in ("y", "z"))]


def claim_marks(cells: verdicts.Cells, a: str, b: str) -> str:
    """The verdicts of "a has less error than b" (both F or baselines), fixed Y Z, square Y Z, blinking Y Z."""
    marks = []
    for s in sc.SCENARIOS:
        for ax in ("y", "z"):
            v = verdicts.judge(cells, less_claim((a, "F"), (b, "F"), s, ax, b))
            marks.append(SYMBOL[v.verdict] if v else "·")
    return " ".join(marks)
