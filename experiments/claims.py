"""The paper's comparative claims as data: each once, with the sentence or table cell it
comes from (Secs. IV-V), and our marked extensions.  `report.py` judges them."""
from __future__ import annotations

from dataclasses import dataclass

import rewards as rw
from scenarios import SCENARIOS

TABLE = {"fixed": 5, "square": 6, "blinking": 7}      # the paper's table of each target
# The paper's Tables 5-7 as printed: the median errors Y, Z of each agent, F then FM columns, and the PD's
# row (the same in both columns).  The unit is the paper's (it names none; protocols.METRICS reads it).
_T = {"fixed": {"C": (169.601, 151.403, 166.922, 211.281), "CE": (270.580, 150.576, 336.036, 112.968),
                "CA": (103.095, 203.972, 161.246, 154.457), "CAE": (89.3708, 216.347, 91.9356, 141.056),
                "ML": (192.755, 117.360, 124.874, 167.104), "MLE": (191.440, 125.371, 120.427, 142.800),
                "MLA": (106.995, 181.061, 64.8968, 113.958), "MLAE": (39.536, 51.4315, 125.353, 122.805),
                "PD": (194.773767, 208.118, 194.774, 208.118)},
      "square": {"C": (184.166, 177.681, 189.982, 216.855), "CE": (264.580, 209.041, 384.108, 141.549),
                 "CA": (123.832, 213.582, 159.404, 186.677), "CAE": (100.680, 210.517, 114.026, 150.481),
                 "ML": (220.008, 153.393, 182.467, 190.611), "MLE": (210.726, 154.562, 142.353, 173.775),
                 "MLA": (122.576, 181.085, 79.970, 118.095), "MLAE": (43.3472, 54.3656, 164.230, 151.103),
                 "PD": (299.611, 318.629, 299.611, 318.629)},
      "blinking": {"C": (74.770, 83.772, 71.722, 75.915), "CE": (86.037, 60.663, 89.645, 56.110),
                   "CA": (52.727, 76.731, 66.527, 71.640), "CAE": (51.554, 67.295, 60.585, 62.225),
                   "ML": (68.559, 71.521, 80.934, 67.519), "MLE": (56.393, 52.823, 68.363, 76.365),
                   "MLA": (77.294, 74.054, 61.153, 77.516), "MLAE": (57.952, 62.598, 60.699, 72.917),
                   "PD": (63.443, 74.056, 63.443, 74.056)}}
PAPER_TABLES = {(agent, training, scenario): v[2 * i:2 * i + 2] for scenario, rows in _T.items()
                for agent, v in rows.items() for i, training in enumerate(("F", "FM"))}
PAPER_REDUCTION = {("fixed", "F"): (0.70, 0.75), ("fixed", "FM"): (0.67, 0.42),      # "Error Reduction Rate",
                   ("square", "F"): (0.86, 0.83), ("square", "FM"): (0.73, 0.63)}    # Tables 5-6 (Y, Z)

@dataclass(frozen=True)
class Claim:
    """One comparative claim.  kind and args say how it is computed (see `claim_statistics`);
    `source` quotes or cites the sentence or table cell it comes from; `ours` marks a claim that
    extends the paper (the paper does not make it), kept so the reader sees the symmetric cases;
    `stat` is the percentile over each seed's test episodes that the claim compares (the median,
    unless the paper's evidence is another part of its boxes)."""
    text: str
    source: str
    kind: str
    args: tuple
    ours: bool = False
    stat: float = 50            # the percentile of each seed's test episodes a cell is (50: the median)


def _cell(a, t, sc, ax="mean"):
    return (a, t, sc, ax)


def paper_claims() -> list:
    """Every comparative claim of Sec. IV and V, each once, as the paper states it; then our
    extensions.  Claims about "the best/worst of the agents" need all eight agents, else skipped."""
    return _fixed_claims() + _moving_and_blinking_claims() + _reward_lessons() + _our_claims()


def _fixed_claims() -> list:
    """Sec. IV.A (and the best-agent claims of Tables 5 and 6)."""
    agents, cell = list(rw.AGENTS), _cell
    achievement, plain = rw.FAMILIES["achievement"], rw.FAMILIES["classical"]
    claims = []
    for sc, table, nums in (("fixed", 5, ("39.5", "51.4")), ("square", 6, ("43.3", "54.4"))):
        for ax, num in zip(("y", "z"), nums):
            claims.append(Claim(f"MLAE-F has the least {ax.upper()} error of the F agents on the {sc} target",
                                f"Table {table}, MLAE F Error {ax.upper()}: {num} (least of the column); "
                                "Sec. IV.A.1 / IV.B.1, Sec. V", "best", ("MLAE", "F", sc, ax, agents)))
    claims += [
        # The paper's evidence is the top of CE's boxes ("close to 350 for Y and 400 for Z", far above
        # its Table 5 medians 270.6 / 150.6), so the claim compares the upper tail: the 90th percentile
        # of each seed's test episodes (the maximum itself is one episode, not a statistic to bootstrap).
        Claim("CE-F has the largest upper errors (90th percentile over test episodes) of the F agents on the "
              "fixed target",
              "Sec. IV.A.1: \"The worst performance was observed for Combined-Exponential (CE), which has reached "
              "an error of close to 350 for Y and 400 for Z\" (Figs. 3-4, box maxima)",
              "worst", ("CE", "F", "fixed", "mean", agents), stat=90),
        Claim("exponential weighting does not help the combined reward: C-F beats CE-F on the fixed target",
              "Sec. IV.A.1: \"incorporating the exponential weighting in the combined rewarding is not useful\"; "
              "Table 5: C 169.6 / 151.4 vs CE 270.6 / 150.6 (holds or equivalent both bear it out)",
              "less", (cell("C", "F", "fixed"), cell("CE", "F", "fixed"))),
    ]
    for ax in ("y", "z"):     # the paper's boxes are one trained agent over its test episodes, per axis
        claims.append(Claim(f"achievement agents (CA, CAE, MLA, MLAE) spread narrower than the others on the "
                            f"fixed target, F, {ax.upper()} axis (per-seed IQR over test episodes)",
                            "Sec. IV.A.1: \"the width of the boxplot is reduced for the achievement-based agents\" "
                            f"(Fig. {3 if ax == 'y' else 4})", "narrower",
                            ([cell(a, "F", "fixed", ax) for a in achievement], [cell(a, "F", "fixed", ax) for a in plain])))
    return claims


def _moving_and_blinking_claims() -> list:
    """Sec. IV.A-C: FM against F, the square target and the blinking target."""
    agents, cell = list(rw.AGENTS), _cell
    claims = []
    claims += [
        Claim("MLA has the least error of the FM agents on the fixed target",
              "Sec. IV.A.1: \"the best agent in the FM training was MLA\"; Table 5: 64.9 / 114.0",
              "best", ("MLA", "FM", "fixed", "mean", agents)),
        Claim("MLAE-F beats MLAE-FM on the fixed target (FM training hurt MLAE)",
              "Sec. IV.A.1, Table 5: 39.5 / 51.4 (F) vs 125.4 / 122.8 (FM)",
              "less", (cell("MLAE", "F", "fixed"), cell("MLAE", "FM", "fixed"))),
        Claim("PD has the most error on the square target (vs every F agent)",
              "Sec. IV.B.1: \"the maximum error has occurred by the PD\"; Table 6: ~300 / 319",
              "worst", ("PD", "F", "square", "mean", agents + ["PD"])),
        Claim("FM agents do worse than F agents on the square target (geometric mean over the eight agents of "
              "each one's FM/F ratio)",
              "Sec. IV.B.1: \"a decline in the performance for the FM agents\"",
              "group_less", ([cell(a, "F", "square") for a in agents], [cell(a, "FM", "square") for a in agents])),
        Claim("MLA has the least error of the FM agents on the square target",
              "Sec. IV.B.1: \"the well-accomplished performance of MLA\"; Table 6: 80.0 / 118.1",
              "best", ("MLA", "FM", "square", "mean", agents)),
        Claim("CE has the most error of the FM agents on the square target",
              "Sec. IV.B.1: \"the least performance of CE\"", "worst", ("CE", "FM", "square", "mean", agents)),
        Claim("CAE-F has the least error of the F agents on the blinking target",
              "Abstract, Sec. V: best \"for a combined agent with both exponential and achievement ... blinking\" "
              "(Table 7's mean favours MLE-F: 54.6 vs 59.4)", "best", ("CAE", "F", "blinking", "mean", agents)),
        Claim("CAE-F has the least Y error of the F agents on the blinking target",
              "Sec. IV.C.1, Table 7: 51.6", "best", ("CAE", "F", "blinking", "y", agents)),
        Claim("MLE-F has the least Z error of the F agents on the blinking target",
              "Sec. IV.C.1, Table 7: 52.8", "best", ("MLE", "F", "blinking", "z", agents)),
        Claim("CAE-FM has the least Y error of the FM agents on the blinking target",
              "Sec. IV.C.1, Table 7: 60.6", "best", ("CAE", "FM", "blinking", "y", agents)),
        Claim("CE-FM has the least Z error of the FM agents on the blinking target",
              "Sec. IV.C.1, Table 7: 56.1", "best", ("CE", "FM", "blinking", "z", agents)),
        Claim("MLAE-F is not the best F agent on the blinking target",
              "Sec. IV.D: \"the superiority of MLAE and MLA was not found for the blinking scenario\"",
              "not_best", ("MLAE", "F", "blinking", "mean", agents)),
        Claim("MLA-FM is not the best FM agent on the blinking target",
              "Sec. IV.D (as above; MLA is the FM agent it names: \"MLA has accomplished the least error for "
              "FM agent\")", "not_best", ("MLA", "FM", "blinking", "mean", agents)),
        Claim("CAE-FM has the least error of the FM agents on the blinking target",
              "Sec. IV.C.1: \"This indicates the superiority of the CAE performance at blinking-targets tracking\" "
              "(after the FM numbers); Table 7 FM: CAE 60.6 / 62.2, least mean", "best",
              ("CAE", "FM", "blinking", "mean", agents)),
        Claim("CAE-F beats CAE-FM on the blinking target (F training better)",
              "Sec. V: best \"for a combined agent with both exponential and achievement rewarding for fixed "
              "trained agent in the case of the blinking target ... training on a fixed target is more effective\"; "
              "Table 7: 51.6 / 67.3 (F) vs 60.6 / 62.2 (FM)",
              "less", (cell("CAE", "F", "blinking"), cell("CAE", "FM", "blinking"))),
        Claim("MLAE-F beats MLAE-FM on the square target (F training better)",
              "Sec. V (as above, for the multistage agent \"in the case of the fixed and square moving target\"); "
              "Table 6: 43.3 / 54.4 (F) vs 164.2 / 151.1 (FM)",
              "less", (cell("MLAE", "F", "square"), cell("MLAE", "FM", "square"))),
    ]
    for ax in ("y", "z"):
        claims.append(Claim(f"FM agents spread wider than F agents on the blinking target, {ax.upper()} axis "
                            "(per-seed IQR over test episodes)",
                            "Sec. IV.C.1: \"the FM trained agents has resulted in a longer box\" "
                            f"(Figs. {13 if ax == 'y' else 14} vs {15 if ax == 'y' else 16})", "narrower",
                            ([cell(a, "F", "blinking", ax) for a in agents], [cell(a, "FM", "blinking", ax) for a in agents])))
    return claims


def _reward_lessons() -> list:
    """Sec. IV.A and IV.E: which reward designs beat which (achievement, exponential, multistage)."""
    cell, claims = _cell, []
    for a in ("CA", "CAE", "MLA"):   # "MLA, CAE and CA have much better performances than both PD and C"
        for b in ("C", "PD"):
            claims.append(Claim(f"{a}-F beats {b} on the fixed target",
                                "Sec. IV.A.1: \"MLA, CAE and CA have provided much better performances than both "
                                "PD and C\"" + ("; Sec. IV.E (CA vs the continuous reward)" if (a, b) == ("CA", "C") else ""),
                                "less", (cell(a, "F", "fixed"), cell(b, "F", "fixed"))))
    claims.append(Claim("CAE-F beats CA-F on the fixed target",
                        "Sec. IV.A.1: \"combining both the achievement rewarding formula and the exponential weighting "
                        "terms provides better performance than using the achievement rewarding alone\"",
                        "less", (cell("CAE", "F", "fixed"), cell("CA", "F", "fixed"))))
    claims.append(Claim("MLAE-F beats MLA-F on the fixed target", "Sec. IV.A.1 (as above, multistage pair)",
                        "less", (cell("MLAE", "F", "fixed"), cell("MLA", "F", "fixed"))))
    # Sec. IV.E names MLA against the combined reward, for no target in particular ("from the three sets
    # of scenarios" belongs to the sentence before).  On the blinking target the paper itself says the
    # reverse for the F agents (Table 7: CA-F 64.7 < MLA-F 75.7 in the mean; Sec. IV.D: MLA's superiority
    # "was not found for the blinking scenario"), so that cell is stated as the table has it.
    mla_vs_ca = "Sec. IV.E: \"the multi-level rewarding based training (MLA) ... is more beneficial ... than " \
                "combining the three variables in one rewarding function\""
    ca_vs_c = "Sec. IV.E: \"achievement rewaeding (CA) is useful for increasing learning effectiveness ... than " \
              "the simple continuous rewarding function\""
    for sc in ("fixed", "square"):
        claims.append(Claim(f"multistage MLA-F beats combined CA-F on the {sc} target", mla_vs_ca,
                            "less", (cell("MLA", "F", sc), cell("CA", "F", sc))))
    claims.append(Claim("combined CA-F beats multistage MLA-F on the blinking target",
                        "Table 7: CA-F 52.7 / 76.7 vs MLA-F 77.3 / 74.1; Sec. IV.D: \"the superiority of MLAE and MLA "
                        "was not found for the blinking scenario\"",
                        "less", (cell("CA", "F", "blinking"), cell("MLA", "F", "blinking"))))
    for sc in ("square", "blinking"):   # achievement (CA) > continuous (C); CA-F vs C on fixed is counted above
        claims.append(Claim(f"achievement CA-F beats classical C-F on the {sc} target", ca_vs_c,
                            "less", (cell("CA", "F", sc), cell("C", "F", sc))))
    for sc in SCENARIOS:      # the same two lessons for the FM agents (Tables 5-7, FM columns)
        if sc == "blinking":  # Table 7's FM columns, like its F columns, put CA ahead of MLA (in the mean, barely)
            claims.append(Claim("combined CA-FM beats multistage MLA-FM on the blinking target",
                                "Table 7 FM: CA-FM 66.5 / 71.6 (mean 69.1) vs MLA-FM 61.2 / 77.5 (mean 69.3); "
                                "Sec. IV.D: \"the superiority of MLAE and MLA was not found for the blinking scenario\"",
                                "less", (cell("CA", "FM", sc), cell("MLA", "FM", sc))))
        else:
            claims.append(Claim(f"multistage MLA-FM beats combined CA-FM on the {sc} target",
                                mla_vs_ca + f"; Table {TABLE[sc]}, FM columns",
                                "less", (cell("MLA", "FM", sc), cell("CA", "FM", sc))))
        claims.append(Claim(f"achievement CA-FM beats classical C-FM on the {sc} target",
                            ca_vs_c + f"; Table {TABLE[sc]}, FM columns",
                            "less", (cell("CA", "FM", sc), cell("C", "FM", sc))))
    return claims


def _our_claims() -> list:
    """Our extensions: the other multistage pairs (the paper names MLA only), and the tuned classical baseline."""
    cell, claims = _cell, []
    for ml, c in (("ML", "C"), ("MLE", "CE"), ("MLAE", "CAE")):
        for sc in ("fixed", "square"):
            claims.append(Claim(f"multistage {ml}-F beats combined {c}-F on the {sc} target",
                                "— (Sec. IV.E's reading extended to the other pairs)", "less",
                                (cell(ml, "F", sc), cell(c, "F", sc)), ours=True))
    for sc in SCENARIOS:
        claims.append(Claim(f"MLAE-F beats the tuned PD on the {sc} target", "— (beyond the paper)", "less",
                            (cell("MLAE", "F", sc), cell("PD-tuned", "F", sc)), ours=True))
    return claims
