"""The search for the paper's test protocol: every candidate reading of the test (protocols.Protocol)
and a grid of the PD's lost gains, the paper's PD flown under each and scored against its row of
Tables 5-7; and the rules that choose the protocols experiments.calibration re-tests (RULES, best_under).

The search factorises: a scenario's two cells depend on the shared readings (metric, error, PD gains)
and that scenario's own readings only.  So each scenario option is flown once for all gains (one
vectorised batch, every gain on the same camera draws), scored under every metric and error, and a
candidate's six log-ratios are its three scenarios' ones.  Written to <out>/ (default results/calibration):
  scenarios.csv   every (shared readings, scenario option): the PD's cells and their ratios to the paper's
  fit.csv         the candidates: for each shared reading, every combination of each scenario's
                  TOP_K best options and those within FAMILY of the paper on both cells, with the six
                  ratios, their max and RMS |log ratio| and whether the scenario order matches; each
                  shared reading's best candidate is its scenarios' best options, so fit.csv holds the
                  best of the whole product (the product's size is in the summary)
"""
from __future__ import annotations

import itertools
import math
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np

import paper_tests
import protocols as pr
import scenarios as sc
import uavtrack as ut
from experiments import claims, files

FAMILY = 1.25                       # "within 25 % on every cell": |log ratio| <= log 1.25
TOP_K = 3                           # per scenario and shared reading, the options fit.csv combines
N_TEST = paper_tests.N_TEST_EPISODES   # test episodes per scenario, as every re-test
PAPER_PD = {s: claims.PAPER_TABLES[("PD", "F", s)] for s in sc.SCENARIOS}    # Tables 5-7, the PD row
ORDER = ("blinking", "fixed", "square")   # the paper's PD, least error first, on both axes

# The candidate readings (protocols.Protocol fields).  Shared by the three scenarios:
SHARED = {"metric": tuple(pr.METRICS), "error": pr.ERRORS, "pd_kp": (0.5, 1.0, 2.0), "pd_kd": (0.5, 1.0, 2.0)}
# Each scenario's own (the fields a flight needs; fixed_ends_on_success is read off the flight):
OPTIONS = {
    "fixed": {"fixed_starts": pr.STARTS, "fixed_steps": (200, 300), "fixed_ends_on_success": (False, True)},
    "square": {"square_side_m": (0.5, 1.0, 1.5), "square_speed_mps": (0.1, 0.2, 0.4), "square_starts": pr.STARTS,
               "square_steps": (200, 400)},
    "blinking": {"blink_jump_scale": (0.0, 0.25, 0.5, 1.0), "blink_period_s": (1.5, 3.0),
                 "blink_camera_off_s": (0.0, 1.0), "blinking_starts": pr.STARTS, "blinking_steps": (200, 300)},
}
POST_HOC = {"metric", "error", "fixed_ends_on_success"}       # scored from a flight, not flown apart


def scenario_options(scenario: str) -> list:
    """Every option of a scenario as Protocol field values ({field: value}); the blinking jumps as a scale
    of the nominal ones; a blinking test with neither jumps nor a blinking camera is no blinking test."""
    names = [k for k in OPTIONS[scenario] if k not in POST_HOC]
    out = []
    for values in itertools.product(*(OPTIONS[scenario][k] for k in names)):
        o = dict(zip(names, values))
        if scenario == "blinking":
            scale = o.pop("blink_jump_scale")
            if scale == 0 and o["blink_camera_off_s"] == 0:
                continue
            o["blink_jump_m"] = tuple(scale * j for j in sc.BLINK_JUMP_M)
        out.append(o)
    return out


def fly_option(scenario: str, option: dict, n: int = N_TEST) -> list:
    """The PD at every gain of SHARED under one scenario option: one row per (metric, error, kp, kd) with
    the median E_y, E_z over the n test episodes and their ratios to the paper's PD."""
    gains = list(itertools.product(SHARED["pd_kp"], SHARED["pd_kd"]))
    flight = {k: v for k, v in option.items() if k not in POST_HOC}
    proto = replace(pr.NOMINAL, **flight)
    cfg = ut.EnvConfig()
    eps = proto.episodes(scenario, n, cfg)
    kp = np.repeat([g[0] for g in gains], n)
    kd = np.repeat([g[1] for g in gains], n)
    base = ut.PDGains()
    kp3, kd3 = np.c_[np.full(len(kp), base.kp[0]), kp, kp], np.c_[np.full(len(kd), base.kd[0]), kd, kd]
    res = ut.evaluate(lambda s, O: ut.pd_action(O, base, cfg, kp3, kd3), sc.concat_episodes([eps] * len(gains)),
                      proto.steps(scenario), seed=sc.TEST_SEEDS[scenario], world=proto.world(scenario),
                      draw_keys=np.tile(np.arange(n), len(gains)))
    rows = []
    for metric, error in itertools.product(SHARED["metric"], SHARED["error"]):
        for end in (OPTIONS["fixed"]["fixed_ends_on_success"] if scenario == "fixed" else (None,)):
            o = dict(option, **({} if end is None else {"fixed_ends_on_success": end}))
            E, _ = replace(proto, metric=metric, error=error, **({} if end is None else
                                                                  {"fixed_ends_on_success": end})).score(res, scenario, cfg.dt_s)
            for g, (gp, gd) in enumerate(gains):
                ey, ez = (float(np.median(E[g * n:(g + 1) * n, ax])) for ax in (0, 1))
                py, pz = PAPER_PD[scenario]
                rows.append({"scenario": scenario, "metric": metric, "error": error, "pd_kp": gp, "pd_kd": gd,
                             "option": option_text(o), "E_y": ey, "E_z": ez, "ratio_y": ey / py, "ratio_z": ez / pz,
                             "_option": o})
    return rows


def option_text(option: dict) -> str:
    return " ".join(f"{k}={v if not isinstance(v, tuple) else '/'.join(f'{x:g}' for x in v)}" for k, v in option.items())


def shared_key(row: dict) -> tuple:
    return tuple(row[k] for k in SHARED)


def max_abs(row: dict) -> float:
    return max(abs(math.log(row["ratio_y"])), abs(math.log(row["ratio_z"])))


def in_family(row: dict) -> bool:
    return max_abs(row) <= math.log(FAMILY)


def search(out: Path, n: int = N_TEST, log=print) -> tuple:
    """Fly every scenario option, write scenarios.csv and fit.csv; return (scenario rows, candidates)."""
    t0, rows = time.perf_counter(), []
    for scenario in sc.SCENARIOS:
        opts = scenario_options(scenario)
        for o in opts:
            rows += fly_option(scenario, o, n)
        log(f"[search] {scenario}: {len(opts)} options x {len(SHARED['pd_kp']) * len(SHARED['pd_kd'])} gains flown, "
            f"{time.perf_counter() - t0:.0f} s", flush=True)
    cands = candidates(rows)
    out.mkdir(parents=True, exist_ok=True)
    fields = ["scenario", "metric", "error", "pd_kp", "pd_kd", "option", "E_y", "E_z", "ratio_y", "ratio_z"]
    files.write_csv(out / "scenarios.csv", [{k: fmt(r[k]) for k in fields} for r in rows], fields)
    files.write_csv(out / "fit.csv", [{k: fmt(c[k]) for k in FIT_FIELDS} for c in cands], FIT_FIELDS)
    log(f"[search] {len(rows)} scenario cells, {len(cands)} candidates written in {time.perf_counter() - t0:.0f} s")
    return rows, cands


RATIOS = [f"ratio_{s}_{ax}" for s in sc.SCENARIOS for ax in ("y", "z")]
FIT_FIELDS = ["protocol", "max_abs_log_ratio", "rms_log_ratio", *RATIOS, "order_matches", "text_supported"]


def fmt(v):
    return f"{v:.6g}" if isinstance(v, float) else v


def candidates(rows: list) -> list:
    """fit.csv's candidates, best (least max |log ratio|, then least RMS) first."""
    by = {}
    for r in rows:
        by.setdefault(shared_key(r), {}).setdefault(r["scenario"], []).append(r)
    out = []
    for key, per in by.items():
        keep = {}
        for s, rs in per.items():
            ranked = sorted(rs, key=lambda r: (max_abs(r), r["option"]))
            keep[s] = ranked[:TOP_K] + [r for r in ranked[TOP_K:] if in_family(r)]
        for combo in itertools.product(*(keep[s] for s in sc.SCENARIOS)):
            out.append(candidate(dict(zip(SHARED, key)), dict(zip(sc.SCENARIOS, combo))))
    return sorted(out, key=lambda c: (c["max_abs_log_ratio"], c["rms_log_ratio"], c["protocol"]))


def candidate(shared: dict, per: dict) -> dict:
    ratios = {f"ratio_{s}_{ax}": per[s][f"ratio_{ax}"] for s in sc.SCENARIOS for ax in ("y", "z")}
    logs = [math.log(v) for v in ratios.values()]
    fields = dict(shared)
    for s in sc.SCENARIOS:
        fields.update(per[s]["_option"])
    proto = replace(pr.NOMINAL, **fields)
    return {"protocol": protocol_text(proto), "max_abs_log_ratio": max(map(abs, logs)),
            "rms_log_ratio": math.sqrt(sum(v * v for v in logs) / len(logs)), **ratios,
            "order_matches": order_matches(ratios), "text_supported": text_supported(proto), "_protocol": proto}


def order_matches(ratios: dict) -> bool:
    """Whether the candidate's PD orders the scenarios as the paper's does on both axes (blinking least)."""
    for ax in ("y", "z"):
        ours = [ratios[f"ratio_{s}_{ax}"] * PAPER_PD[s][ax == "z"] for s in ORDER]
        if not ours[0] < ours[1] < ours[2]:
            return False
    return True


def text_supported(p: pr.Protocol) -> bool:
    """The readings the paper's sentences support one by one: an error "accumulated" and a "root mean
    square" at once (the root of the accumulated squares); the only starts the paper gives, RP, for the
    fixed target; a tag that "moves in a disconnected way" on the blinking test (jumps); a square of a
    side the paper names (0.5, 1, 1.5 m).  The rest is not given, so any value is supported."""
    return (p.metric == "root_sum_sq" and p.fixed_starts == "rp" and max(p.blink_jump_m) > 0
            and p.square_side_m in (0.5, 1.0, 1.5))


def protocol_text(p: pr.Protocol) -> str:
    """The fields where a protocol differs from the nominal one ("nominal" if none), as k=v words."""
    nominal = asdict(pr.NOMINAL)
    d = {k: v for k, v in asdict(p).items() if v != nominal[k]}
    return option_text(d) if d else "nominal"


def parse_fields(text: str) -> dict:
    """option_text's inverse: {Protocol field: value} from "k=v" words."""
    types = {k: type(v) for k, v in asdict(pr.NOMINAL).items()}
    fields = {}
    for word in text.split():
        k, v = word.split("=", 1)
        t = types[k]
        fields[k] = (tuple(float(x) for x in v.split("/")) if t is tuple else v == "True" if t is bool
                     else int(float(v)) if t is int else t(v))
    return fields


def parse_protocol(text: str) -> pr.Protocol:
    """protocol_text's inverse (for fit.csv's protocol column)."""
    return pr.NOMINAL if text == "nominal" else replace(pr.NOMINAL, **parse_fields(text))


# --------------------------------------------------------------------------- the chosen protocols

RULES = {   # the protocols re-tested: the best candidate of the whole product among the scenario rows a rule keeps
    "pd_fit": lambda r: True,
    "pd_fit_text": lambda r: text_row(r),
    "pd_fit_sum_abs_dt": lambda r: r["metric"] == "sum_abs_dt",
    "pd_fit_offset": lambda r: r["scenario"] != "fixed" or r["_option"]["fixed_starts"] == "offset",
}


def text_row(r: dict) -> bool:
    """A scenario row of a candidate the paper's sentences support one by one (text_supported)."""
    o = r["_option"]
    return r["metric"] == "root_sum_sq" and {"fixed": lambda: o["fixed_starts"] == "rp",
                                             "square": lambda: o["square_side_m"] in (0.5, 1.0, 1.5),
                                             "blinking": lambda: max(o["blink_jump_m"]) > 0}[r["scenario"]]()


def best_under(rows: list, keep) -> dict | None:
    """The best candidate of the whole product (least max |log ratio|, then least RMS) whose scenario rows
    `keep` accepts, exactly: for each shared reading the least reachable max M over the scenarios, then
    in each scenario the option of least squared log ratios among those within M."""
    by = {}
    for r in rows:
        if keep(r):
            by.setdefault(shared_key(r), {}).setdefault(r["scenario"], []).append(r)
    best = None
    for key, per in by.items():
        if len(per) < len(sc.SCENARIOS):
            continue
        m = max(min(max_abs(r) for r in rs) for rs in per.values())
        sq = lambda r: math.log(r["ratio_y"]) ** 2 + math.log(r["ratio_z"]) ** 2
        pick = {s: min((r for r in per[s] if max_abs(r) <= m), key=lambda r: (sq(r), r["option"])) for s in sc.SCENARIOS}
        c = candidate(dict(zip(SHARED, key)), pick)
        if best is None or (c["max_abs_log_ratio"], c["rms_log_ratio"], c["protocol"]) < \
                (best["max_abs_log_ratio"], best["rms_log_ratio"], best["protocol"]):
            best = c
    return best


def read_scenarios(path: Path) -> list:
    """scenarios.csv's rows, numbers as numbers and each option as Protocol field values."""
    out = []
    for r in files.read_csv(path):
        row = {k: float(v) if k in ("pd_kp", "pd_kd", "E_y", "E_z", "ratio_y", "ratio_z") else v for k, v in r.items()}
        row["_option"] = parse_fields(r["option"])
        out.append(row)
    return out
