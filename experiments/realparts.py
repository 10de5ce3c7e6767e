"""The cheap world model checked against the real parts it stands for: results/realparts/summary.md.

    python -m experiments.realparts               # the summary, from the committed measurements (no extras)
    python -m experiments.realparts --time        # time a detector frame and one re-test (the extras): timing.json

It reads what the studies measured and wrote, and recomputes nothing but means and verdicts:
  * the real detector's grid and the fit of the cheap model's laws (experiments.detector_grid:
    detector_fit.json; the grid's own tables in detector_summary.md);
  * the engine's re-tests beside the point mass on the same episodes (experiments.engine_study:
    engine_<world>__<label>__n32.csv), the matched engine judged by engine_study.agrees;
  * the real detector in the loop, rung detector_apriltag (experiments.fidelity --rungs detector_apriltag
    --out results/realparts/spot), beside the cheap model's rows of the same actors on the same episodes
    (results/fidelity/nominal);
  * the ladder's calibrated rungs beside the guessed ones they replace (results/fidelity/<rung>): which
    verdicts each keeps, decides, loses or reverses.
"""
from __future__ import annotations

import argparse
import collections
import json
import sys
import time
from pathlib import Path

import numpy as np

from ladder import detector
from ladder import fidelity as fd
import paper_tests
import scenarios as sc
import uavtrack as ut
from tag_camera import CameraConfig
from experiments import claims, detector_grid, engine_study, fidelity as study, figures, files, provenance, verdicts
from experiments.engine_study import cell_text, means

ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "results" / "realparts"
LADDER = ROOT / "results" / "fidelity"
SPOT = OUT / "spot"
HERE = OUT / "here"                         # ladder rungs re-tested on this machine (the machine's own effect)
N_TEST = paper_tests.N_TEST_EPISODES
# each calibrated rung beside the guessed rung it replaces (decision 31)
REPLACES = (("tag_pose_0.5", "tag_pose_calibrated"), ("dropout_flight", "dropout_calibrated"),
            ("dropout_flight_slow", "dropout_calibrated_slow"), ("realistic", "realistic_calibrated"))
BEYOND = ("nominal", "autopilot_0.5")       # the measured stock lag, beyond the ladder's 0.3 s
LADDER_RUNGS = tuple(r for pair in (*REPLACES, BEYOND) for r in pair)
ENGINE_WORLDS = ("pointmass", "matched", "stock")


# --------------------------------------------------------------------------- cells

def engine_cells() -> dict:
    """{label: {world: {scenario: mean cell}}} of the engine study's 32-episode re-tests."""
    out = {}
    for (world, label, n), cell in engine_study.retest_cells(OUT).items():
        if world in ENGINE_WORLDS and n == N_TEST:
            out.setdefault(label, {})[world] = cell
    return out


def spot_rows() -> tuple:
    """(the detector rung's rows, the cheap model's: the nominal rung of the same actors re-tested on this
    machine, results/realparts/spot/nominal), each test episode once.  Not the ladder's committed nominal
    rows: some of those were made on another instruction-set path (docs/results.md, "Machines")."""
    return study.rung_rows(SPOT / detector.RUNG_NAME), study.rung_rows(SPOT / "nominal")


# --------------------------------------------------------------------------- verdicts

def claim_list(cells: dict) -> list:
    """The claims the fidelity study judges at every rung: the paper's, the engineer's, the arms'."""
    return claims.paper_claims() + study.engineer_claims() + study.arm_claims(study.arm_labels(cells))


def changes(cells: dict, old: str, new: str, claim_list_: list) -> dict:
    """What the rung `new` does to the verdicts of `old`: counts of same, newly decided, lost (to
    inconclusive), reversed (holds <-> does not hold) and other changes, over the claims judged at both."""
    out = collections.Counter()
    for c in claim_list_:
        a, b = study.verdict_of(cells[old], c), study.verdict_of(cells[new], c)
        if "n/a" not in (a, b):
            out["claims"] += 1
            out[study.verdict_change(a, b)] += 1
    return {k: out[k] for k in ("claims", "same", "decided", "lost", "reversed", "other")}


# --------------------------------------------------------------------------- summary

def inputs() -> list:
    files = [OUT / "detector_grid.csv", OUT / "detector_fit.json", *sorted(OUT.glob(f"engine_*__*__n{N_TEST}.csv"))]
    here = sorted(HERE.iterdir()) if HERE.is_dir() else []
    files += [p for d in (SPOT / detector.RUNG_NAME, SPOT / "nominal", *here, *(LADDER / r for r in LADDER_RUNGS))
              for p in (d / "baselines.csv", d / "runs.csv") if p.exists()]
    if (OUT / "timing.json").exists():
        files.append(OUT / "timing.json")
    return files + [Path(__file__), ROOT / "ladder" / "fidelity.py", ROOT / "ladder" / "detector.py"]


def quadratic(abc: tuple) -> str:
    """a + b r + c r^2 as text, each sign written once."""
    a, b, c = abc
    sign = lambda v: "−" if v < 0 else "+"
    return f"{a:.2e} {sign(b)} {abs(b):.2e} r {sign(c)} {abs(c):.2e} r²"


def head_on_table(fit: dict) -> list:
    h, today, fid = fit["head_on_1.5m"], fit["today_at_1.5m"], fd.Fidelity()
    lat = 1000 * detector_grid.lateral_std(h)
    cam = CameraConfig()
    return ["| at 1.5 m, head-on | real detector (AprilTag 3 + IPPE) | today's model (tag_camera; + R5 at 0.5 px) | "
            "calibrated model |", "|---|---|---|---|",
            f"| detection rate | {h['p_detect']:.3f} ({int(h['frames'])} frames) | 1 geometric, then the channel's "
            f"{1 - cam.dropout_rate:.2f} | 1 (apparent cell {fit['cell_px_at_1.5m']:.2f} px > {fid.dropout.cell_ok_px} px), "
            f"then the channel's {1 - cam.dropout_rate:.2f} |",
            f"| lateral pose std (mm) | {lat:.2f} | {1000 * today['tag_camera_std_m']:.1f}; + R5: "
            f"{1000 * np.hypot(today['tag_camera_std_m'], today['R5_0.5px_lat_depth_std_m'][0]):.1f} | "
            f"{1000 * fd.pose_std(1.5, fid.tag_pose.std_lateral_abc):.2f} |",
            f"| depth pose std (mm) | {1000 * h['depth_std_m']:.2f} (bias {1000 * h['depth_bias_m']:.1f}) | "
            f"{1000 * today['tag_camera_std_m']:.1f}; + R5: "
            f"{1000 * np.hypot(today['tag_camera_std_m'], today['R5_0.5px_lat_depth_std_m'][1]):.1f} | "
            f"{1000 * fd.pose_std(1.5, fid.tag_pose.std_depth_abc):.2f} |"]


def summary() -> str:
    fit = json.loads((OUT / "detector_fit.json").read_text())
    grid = files.read_csv(OUT / "detector_grid.csv")
    fid = fd.Fidelity()
    eng = engine_cells()
    spot = tuple(map(means, spot_rows())) if (SPOT / detector.RUNG_NAME / "baselines.csv").exists() else None
    L = ["# The cheap world model against the real parts", "",
         "Made by `python -m experiments.realparts` (experiments/realparts.py) from the studies' committed "
         "measurements; each section names the command that made them.", "",
         provenance.inputs_line(inputs(), OUT), "",
         "## The camera model against a real detector", "",
         "`python -m experiments.detector_grid --grid --fit`: "
         f"{len(grid)} cells of {'/'.join(sorted({r['frames'] for r in grid}))} rendered frames over range, view angle, "
         "blur, motion, pixel noise and detector settings (detector_summary.md has the grid's tables and the "
         "figure detector_fit.png).", ""]
    L += head_on_table(fit)
    L += ["", "The laws fitted to the grid, now the calibrated rungs' (fidelity.Fidelity's `*_calibrated` "
          "fields), beside the guesses they replace:", "",
          "| law | calibrated (fit) | guessed (today's rungs) |", "|---|---|---|",
          "| R5 pose noise | lateral %s, depth %s (m): at 1.5 / 3 / 5 m "
          "%.1f / %.1f / %.1f mm lateral, %.1f / %.1f / %.1f mm depth, in place of the model's noise | corner noise "
          "0.3 / 0.5 / 1 px on top of tag_camera's 2 mm + 2 mm/m |" % (
              quadratic(fid.tag_pose.std_lateral_abc), quadratic(fid.tag_pose.std_depth_abc),
              *(1000 * fd.pose_std(r, fid.tag_pose.std_lateral_abc) for r in (1.5, 3, 5)),
              *(1000 * fd.pose_std(r, fid.tag_pose.std_depth_abc) for r in (1.5, 3, 5))),
          f"| R6 range and view angle | one ramp in the apparent cell f L / 8 / r · cos angle: detected above "
          f"{fid.dropout.cell_ok_px} px, missed below {fid.dropout.cell_fail_px} px (residual {fit['apparent_cell_residual_rms']:.3f}) | "
          f"range {fid.dropout.range_ok_m:g}–{fid.dropout.range_fail_m:g} m × angle {np.rad2deg(fid.dropout.view_angle_ok_rad):.0f}–"
          f"{np.rad2deg(fid.dropout.view_angle_fail_rad):.0f}° ramps (residual on the grid {fit['pose_cells_residual_rms']:.3f}) |",
          f"| R6 blur | {fid.dropout.blur_ok_cells:.2f}–{fid.dropout.blur_fail_cells:.2f} tag cells ({fid.dropout.blur_ok_cells * fit['cell_px_at_1.5m']:.1f}–"
          f"{fid.dropout.blur_fail_cells * fit['cell_px_at_1.5m']:.1f} px at 1.5 m) | {fid.dropout.blur_ok_px:g}–{fid.dropout.blur_fail_px:g} px "
          "at any range |", ""]
    L += changes_section()
    L += engine_section(eng)
    L += detector_section(spot)
    L += timing_section()
    if figure(OUT / "agreement.png", eng, spot):
        L += ["![agreement](agreement.png)", ""]
    md = "\n".join(L) + "\n"
    files.atomic_write(OUT / "summary.md", lambda tmp: Path(tmp).write_text(md))
    return md


def changes_section() -> list:
    new = [r for _, r in (*REPLACES, BEYOND)]
    command = ("`python -m experiments.fidelity --grid results/paper20 results/fidelity/arms/* --rungs "
               + " ".join(new) + "`")
    if not all((LADDER / r / "baselines.csv").exists() for r in LADDER_RUNGS):
        return ["## What the calibration changes", "", f"Not yet: re-test the calibrated rungs ({command}).", ""]
    rows = {r: study.rung_rows(LADDER / r) for r in LADDER_RUNGS}
    cells = {r: verdicts.Cells(rows[r]) for r in LADDER_RUNGS}
    actors = len({(x["agent"], x["training"], x["seed"]) for x in rows[new[0]] if x["training"] != "-"})
    claim_list_ = claim_list(cells)
    L = ["## What the calibration changes in the ladder's verdicts", "",
         command + f" ({actors} actors and four baselines, "
         f"{N_TEST} episodes a scenario; the guessed rungs stay as named readings). Every claim the fidelity study "
         "judges (the paper's, against the baselines tuned in the rung, the retrained arms'), at the guessed rung "
         f"and at its calibrated one; last, the nominal world against {BEYOND[1]}, the stock autopilot's measured "
         "attitude lag:", "",
         "| guessed → calibrated | claims judged | same verdict | newly decided | now inconclusive | reversed | "
         "other change |", "|---|---|---|---|---|---|---|"]
    for old, new in (*REPLACES, BEYOND):
        c = changes(cells, old, new, claim_list_)
        L.append(f"| {old} → {new} | {c['claims']} | {c['same']} | {c['decided']} | {c['lost']} | {c['reversed']} | "
                 f"{c['other']} |")
    here = sorted(d.name for d in HERE.iterdir() if (d / "baselines.csv").exists()) if HERE.is_dir() else []
    if here:
        L += ["", "The guessed rungs' committed rows of seeds 14–19 were made on another instruction-set path "
              "(docs/results.md, \"Machines\"), the calibrated rungs' here. The machine alone: the committed rows of "
              f"{len(here)} rungs against the same rungs re-tested on this machine (`--rungs {' '.join(here)} --out "
              "results/realparts/here --no-summary`):", "",
              "| committed → re-tested here | claims judged | same verdict | newly decided | now inconclusive | "
              "reversed | other change |", "|---|---|---|---|---|---|---|"]
        for r in here:
            c = changes({"committed": cells.get(r) or verdicts.Cells(study.rung_rows(LADDER / r)),
                         "here": verdicts.Cells(study.rung_rows(HERE / r))}, "committed", "here", claim_list_)
            L.append(f"| {r} | {c['claims']} | {c['same']} | {c['decided']} | {c['lost']} | {c['reversed']} | "
                     f"{c['other']} |")
    L += ["", "The cells (E_y / E_z, cm; the grid's cell: the median over seeds of each seed's median, "
          "verdicts.Cells.point):", "", "| cell | " + " | ".join(LADDER_RUNGS) + " |",
          "|---|" + "---|" * len(LADDER_RUNGS)]
    for agent in ("PD", "PID-tuned", "C", "CA", "MLAE"):
        for scenario in paper_tests.SCENARIOS:
            L.append(f"| {agent if agent in study.BASELINE_LABELS else agent + '-F'}, {scenario} | " + " | ".join(
                study.cell_text(cells[r], agent, "F", scenario) for r in LADDER_RUNGS) + " |")
    return L + [""]


def engine_section(cells: dict) -> list:
    """The engine's cells (engine_cells) beside the point mass's."""
    if not cells:
        return []
    L = ["## The point mass against a rigid-body engine", "",
         "`python -m experiments.engine_study retest <world> <labels>` (PyFlyt QuadX on PyBullet; engine_summary.md "
         "has the step responses and the lags). Mean E_y / E_z (cm) and exits over the same "
         f"{N_TEST} test episodes per scenario; **matched** agrees with the point mass where both axes are within "
         f"{engine_study.TOLERANCE_REL:.0%} or {engine_study.TOLERANCE_CM} cm of it (stated before the runs).", "",
         "| label | scenario | point mass | matched | agrees | stock |", "|---|---|---|---|---|---|"]
    held = total = 0
    for label, worlds in sorted(cells.items(), key=lambda kv: (kv[0] not in engine_study.BASELINE_LABELS, kv[0])):
        for scenario in sc.SCENARIOS:
            pm, mt, st = (worlds.get(w, {}).get(scenario) for w in ENGINE_WORLDS)
            if pm is None:
                continue
            ok = "–"
            if mt is not None:
                agree = engine_study.agrees(mt, pm)
                held, total, ok = held + agree, total + 1, "yes" if agree else "**no**"
            L.append(f"| {label} | {scenario} | {cell_text(pm)} | {cell_text(mt)} | {ok} | {cell_text(st)} |")
    return L + ["", f"The matched engine agrees in {held} of {total} label × scenario cells.", ""]


def figure(path: Path, eng: dict, spot: tuple | None) -> Path | None:
    """agreement.png: each real part against the cheap model, cell by cell (mean E_y and E_z over the same
    episodes, one point per label x scenario x axis, log-log): the matched and the stock engine against the
    point mass, the real detector against the camera model; the matched engine's tolerance shaded.
    `eng`: engine_cells(); `spot`: the means of spot_rows() (real, cheap), or None."""
    pairs = []
    for world in ("matched", "stock"):
        pairs.append((f"{world} engine vs point mass", "point mass", [
            (w["pointmass"][s][k], w[world][s][k], s) for w in eng.values() if "pointmass" in w and world in w
            for s in sc.SCENARIOS if s in w["pointmass"] and s in w[world] for k in (0, 1)]))
    if spot is not None:
        real, cheap = spot
        pairs.append(("real detector vs camera model", "camera model", [
            (cheap[key][s][k], real[key][s][k], s) for key in real if key in cheap
            for s in paper_tests.SCENARIOS if s in real[key] and s in cheap[key] for k in (0, 1)]))
    pairs = [p for p in pairs if p[2]]
    if not pairs:
        return None
    fig, axes = figures.plt.subplots(1, len(pairs), figsize=(4.2 * len(pairs), 4.2), squeeze=False)
    lim = (1.0, 120.0)
    x = np.geomspace(*lim, 50)
    for ax, (title, xlabel, pts) in zip(axes[0], pairs):
        ax.fill_between(x, x - np.maximum(engine_study.TOLERANCE_REL * x, engine_study.TOLERANCE_CM),
                        x + np.maximum(engine_study.TOLERANCE_REL * x, engine_study.TOLERANCE_CM), color="0.9",
                        label=f"within {engine_study.TOLERANCE_REL:.0%} or {engine_study.TOLERANCE_CM} cm")
        ax.plot(lim, lim, "k-", lw=0.6)
        for i, scenario in enumerate(sc.SCENARIOS):
            xs = [p[0] for p in pts if p[2] == scenario]
            ys = [p[1] for p in pts if p[2] == scenario]
            ax.plot(xs, ys, "o", ms=3, color=f"C{i}", label=scenario, alpha=0.8)
        ax.set(xscale="log", yscale="log", xlim=lim, ylim=lim, xlabel=f"{xlabel}: mean E (cm)",
               ylabel="real part: mean E (cm)", title=title)
        ax.legend(fontsize=7)
    fig.suptitle("The real parts against the cheap model, cell by cell (each label x scenario x axis, same episodes)",
                 fontsize=9)
    fig.tight_layout(rect=(0, 0.03, 1, 0.95))
    return figures.save(fig, path, "python -m experiments.realparts")


def detector_section(spot: tuple | None) -> list:
    """The detector rung's mean cells beside the cheap model's (`spot`: the means of spot_rows(), or None)."""
    if spot is None:
        return []
    mr, mc = spot
    L = ["## The real detector in the loop (rung detector_apriltag)", "",
         "`python -m experiments.fidelity --rungs detector_apriltag nominal --out results/realparts/spot --no-summary` with one seed of "
         "every agent × F/FM (s14), one of each retrained arm (s0) and the four baselines (the PD and PID 'tuned in "
         "the rung' are tuned in the nominal world: a gain search through the detector is not run). Today's "
         "simulator with every camera frame rendered and detected by AprilTag 3 in place of the camera model "
         "(experiments.detector; the channel's misses still apply), beside the cheap model: the same actors "
         f"re-tested in the nominal rung on the same machine (`--rungs nominal`, the same folder), the same {N_TEST} "
         "episodes per scenario. Mean E_y / E_z (cm) and exits.", "",
         "| label | scenario | cheap model | real detector | difference E_y / E_z |", "|---|---|---|---|---|"]
    diffs = []
    for key in sorted(mr, key=lambda k: (k[0] not in study.BASELINE_LABELS, k)):
        for scenario in paper_tests.SCENARIOS:
            a, b = mc.get(key, {}).get(scenario), mr[key].get(scenario)
            if b is None:
                continue
            diff = "–" if a is None else f"{b[0] - a[0]:+.2f} / {b[1] - a[1]:+.2f}"
            if a is not None:
                diffs.append((b[0] - a[0], b[1] - a[1]))
            name = key[0] if key[1] == "-" else f"{key[0]}-{key[1]}-s{key[2]}"
            L.append(f"| {name} | {scenario} | {cell_text(a)} | {cell_text(b)} | {diff} |")
    if diffs:
        dy, dz = np.abs(np.array(diffs)).T
        L += ["", f"Over the {len(diffs)} label × scenario cells the real detector moves mean E_y by {np.median(dy):.2f} cm "
              f"(median; largest {dy.max():.2f}) and mean E_z by {np.median(dz):.2f} cm (largest {dz.max():.2f})."]
    return L + [""]


def timing_section() -> list:
    p = OUT / "timing.json"
    if not p.exists():
        return []
    t = json.loads(p.read_text())
    w = t["window_check"]
    return ["## Cost", "", "`python -m experiments.realparts --time` (CPU time of one process, this machine):", "",
            f"- a real detector frame in the loop (render in the window, detect, solve): {t['ms_per_frame']:.1f} ms "
            f"(whole image: {t['ms_per_frame_whole_image']:.1f} ms); the window against the whole image "
            f"(`detector.window_check`, {w['frames']} noise-free frames): {w['detection_mismatches']} detections differ, "
            f"corners within {w['corner_diff_max_px']:.2f} px (median {w['corner_diff_median_px']:.3f}) where both "
            f"detect ({w['detected']});",
            f"- one policy's re-test with the real detector ({N_TEST} episodes of the three scenarios, "
            f"{t['frames_per_retest']} frames): {t['s_per_retest']:.0f} s, against {t['s_per_retest_cheap']:.1f} s "
            "with the camera model;",
            f"- the engine: {t['engine_ms_per_control_step_per_uav']:.2f} ms per 1/120 s control step per UAV, "
            f"{t['engine_s_per_retest']:.0f} s a policy and setting for the three scenarios.", ""]


def measure_time() -> dict:
    """CPU times of a detector frame (window and whole image), of one PD re-test with the detector and with
    the camera model, and of the engine (from the re-test files' timing)."""
    detector.extras()
    cfg, rng = CameraConfig(), np.random.default_rng(0)
    pos, tag = np.array([-1.5, 0.05, 1.02]), np.array([0.0, 0.0, 1.0])
    per = {}
    for name, sensor in (("ms_per_frame", detector.RUNG_SENSOR), ("ms_per_frame_whole_image", detector.Sensor())):
        t = time.process_time()
        for _ in range(50):
            detector.frame(pos, 0.01, 0.02, 0.0, tag, rng, cfg, sensor, (0.1, 0.2, 0.1))
        per[name] = 1000 * (time.process_time() - t) / 50
    per["window_check"] = detector.window_check()
    pd = ut.pd_policy(ut.PDGains())
    t = time.process_time()
    paper_tests.score(pd, N_TEST, fidelity=detector.RUNG_NAME)
    per["s_per_retest"] = time.process_time() - t
    t = time.process_time()
    paper_tests.score(pd, N_TEST)
    per["s_per_retest_cheap"] = time.process_time() - t
    per["frames_per_retest"] = N_TEST * sum(sc.TEST_STEPS.values())
    timing = [json.loads(p.read_text()) for p in sorted(OUT.glob("engine_matched__*__n32.timing.json"))]
    timing = [x for x in timing if len(x["scenarios"]) == 3]
    per["engine_ms_per_control_step_per_uav"] = 1000 * float(np.median([x["s_per_control_step_per_uav"] for x in timing]))
    per["engine_s_per_retest"] = float(np.median([x["seconds"] for x in timing]))
    return per


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--time", action="store_true", help="time a detector frame and a re-test first (the extras)")
    a = p.parse_args(argv)

    def body():
        if a.time:
            files.write_json(OUT / "timing.json", {k: round(v, 4) if isinstance(v, float) else v
                                                   for k, v in measure_time().items()})
        print(summary())
    return files.run_command(body, (ImportError,))


if __name__ == "__main__":
    sys.exit(main())
