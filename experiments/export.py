"""A trained actor as a policy file and its card, for the onboard loop (onboard.py, numpy only):

    python run_experiments.py --export RUN_OR_ACTOR --to DIR

writes DIR/actor.npz (the actor's float32 weights W0, b0, W1, b1, W2, b2; x @ W + b), DIR/policy.json (the card,
format onboard.CARD_FORMAT version onboard.CARD_VERSION, decision 34) and DIR/POLICY.md, rendered from it.  The
card holds everything the loop reads (the control rate, the estimator's constants, the state's layout and
history, the actor's sizes, the action's clip and scale, the PD that flies x and yaw) and what a user
needs to judge it (the training world and range, the run's settings and commit, the errors measured in
each world the committed rows flew it in).  The export checks itself: the numpy actor against the torch
actor on states of the simulator's test episodes (the largest difference is in the card), then the card
loaded back by onboard.load.
"""
from __future__ import annotations

import csv
import hashlib
import io
import json
import zipfile
from pathlib import Path

import numpy as np

import checkpoints
import ladder
import onboard
import paper_tests
import uavtrack as ut
from experiments import files, provenance
from experiments.files import UsageError

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "results"
ZIP_TIME = (1980, 1, 1, 0, 0, 0)          # the npz's members dated alike: an export is the same bytes every time


def export_command(source, to) -> None:
    """`--export RUN_OR_ACTOR --to DIR`, refused with one UsageError naming the value."""
    if source is None or to is None:
        raise UsageError("--export RUN_OR_ACTOR and --to DIR go together: give both")
    card = export(source, to)
    print(f"wrote {Path(to) / onboard.WEIGHTS_FILE}, {onboard.CARD_FILE}, {onboard.CARD_PAGE}: "
          f"{card['training']['label']} ({card['training']['run']}), {len(card['state']['layout'])} inputs, "
          f"numpy vs torch actor within {card['actor']['check']['max_abs_diff']:.1e}")


def export(source, to) -> dict:
    """Write the policy of `source` (a run folder or its actor.pt) to the folder `to`; its card."""
    path = Path(source)
    try:
        agent = checkpoints.load_agent(path)
        ckpt = checkpoints.read_checkpoint(agent.path)
    except checkpoints.CheckpointError as e:
        raise UsageError(f"--export: {e}") from None
    settings = checkpoints.normalise_settings(ckpt["settings"])
    tc, _, env_cfg, td3_cfg = checkpoints.configs(settings)
    if td3_cfg.bf16_hidden:
        raise UsageError(f"--export {source}: its actor computes in bfloat16 (--bf16), which the float32 loop "
                         f"does not reproduce: export an fp32 run")
    out = Path(to)
    if out.exists() and not out.is_dir():
        raise UsageError(f"--to {out} is a file: give a folder")
    actor = checkpoints.load_actor(ckpt["actor"], td3_cfg, env_cfg).actor
    weights = tuple((w[0].numpy().copy(), b[0, 0].numpy().copy()) for w, b in zip(actor.weights, actor.biases))
    blob = npz_bytes(weights)
    run_dir = agent.path.parent
    meta = json.loads((run_dir / "meta.json").read_text()) if (run_dir / "meta.json").is_file() else {}
    card = {
        "format": onboard.CARD_FORMAT, "version": onboard.CARD_VERSION,
        "control": {"dt_s": env_cfg.dt_s, "rate_hz": round(1 / env_cfg.dt_s, 9),
                    "note": "one tick a control period: a camera frame (or its miss), the odometry, then the commands"},
        "inputs": INPUTS,
        "estimator": {"pos_filter_alpha": env_cfg.pos_filter_alpha, "vel_filter_beta": env_cfg.vel_filter_beta,
                      "acc_filter_alpha": env_cfg.acc_filter_alpha, "update": ESTIMATOR},
        "state": {"action_history": env_cfg.action_history, "state_history": env_cfg.state_history,
                  "order": "newest first", "before_start": "zeros",
                  "layout": onboard.state_layout(env_cfg.action_history, env_cfg.state_history)},
        "actor": {"weights": onboard.WEIGHTS_FILE, "sha256": hashlib.sha256(blob).hexdigest(),
                  "layers": [list(w.shape) for w, _ in weights], "hidden_activation": "relu",
                  "output_activation": "tanh", "max_action": float(actor.max_action), "dtype": "float32",
                  "check": actor_check(weights, actor, env_cfg)},
        "action": {"clip": [-1.0, 1.0], "max_accel_mps2": env_cfg.max_accel_mps2, "axes": ["y", "z"],
                   "note": "accel_y, accel_z = max_accel_mps2 * clip(actor(s), -1, 1)"},
        "pd": {"d_ref_m": env_cfg.d_ref_m, "kp_x": ut.PDGains().kp[0], "kd_x": ut.PDGains().kd[0],
               "kp_yaw": ut.PDGains().kp_yaw,
               "note": "accel_x = kp_x (x_rel - d_ref_m) + kd_x vx_rel (the estimate); yaw_rate = -kp_yaw yaw"},
        "outputs": OUTPUTS,
        "training": {"agent": ckpt["agent"], "label": agent.agent, "training": agent.training, "seed": agent.seed,
                     "run": _shown(run_dir), "world": tc.fidelity, "range": training_range(settings),
                     "commit": meta.get("commit"), "best_step": ckpt.get("best_step"), "settings": settings},
        "measured": measured(run_dir, agent),
        "exported_by": provenance.git_commit(),
    }
    out.mkdir(parents=True, exist_ok=True)
    files.atomic_write(out / onboard.WEIGHTS_FILE, lambda tmp: Path(tmp).write_bytes(blob))
    files.write_json(out / onboard.CARD_FILE, card)
    files.atomic_write(out / onboard.CARD_PAGE, lambda tmp: Path(tmp).write_text(render(card)))
    onboard.load(out)                                   # the card reads back, or the export fails here
    return card


# What the card says of the loop's inputs and outputs (its frames, units, signs).
INPUTS = {
    "tag": {"what": "the tag centre minus the UAV as the camera's pose estimate gives it, rotated into the level "
                    "heading frame with the autopilot's roll and pitch; null (or not finite) on a missed frame",
            "frame": "level heading frame: x forward along the heading, y left, z up", "unit": "m", "shape": [3]},
    "velocity": {"what": "the UAV's own velocity from its odometry (the autopilot's estimate)",
                 "frame": "level heading frame (as tag)", "unit": "m/s", "shape": [3]},
    "yaw": {"what": "the UAV's heading relative to facing the tag squarely (the tag's normal)", "unit": "rad",
            "sign": "+ counter-clockwise seen from above (turned left)", "shape": []},
    "latency": "none modelled in the loop: it takes each frame as the camera delivers it, late or not",
}
ESTIMATOR = ("first detection: rel_pos = tag, rel_vel = rel_acc = 0, prev_vel = velocity; each later tick: "
             "vel_pred = rel_vel - (velocity - prev_vel); pos_pred = rel_pos + dt vel_pred; r = tag - pos_pred "
             "on a detection, else 0; rel_vel' = vel_pred + (beta / dt) r; rel_pos = pos_pred + alpha r; "
             "rel_acc += acc_alpha ((rel_vel' - rel_vel) / dt - rel_acc); prev_vel = velocity")
OUTPUTS = {"accel_mps2": {"what": "the commanded acceleration, gravity compensated by the autopilot (as "
                                  "quad_dynamics.inverse_kinematics)", "frame": "level heading frame (x forward, "
                                  "y left, z up)", "unit": "m/s^2", "shape": [3]},
           "yaw_rate_radps": {"what": "the commanded yaw rate", "unit": "rad/s",
                              "sign": "+ counter-clockwise seen from above", "shape": []},
           "before the first detection": "zeros: hover, heading held"}


def npz_bytes(weights: tuple) -> bytes:
    """The weights as an .npz (W0, b0, W1, ...), its members dated alike so that the bytes are the same each time."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_STORED) as z:
        for l, (W, b) in enumerate(weights):
            for name, a in ((f"W{l}", W), (f"b{l}", b)):
                member = io.BytesIO()
                np.lib.format.write_array(member, np.ascontiguousarray(a, np.float32), allow_pickle=False)
                z.writestr(zipfile.ZipInfo(f"{name}.npy", ZIP_TIME), member.getvalue())
    return buf.getvalue()


def actor_check(weights: tuple, torch_actor, env_cfg: ut.EnvConfig) -> dict:
    """The numpy actor against the torch actor on the states of the test episodes of the PD flying them."""
    import torch
    states = []
    policy = ut.pd_policy(ut.PDGains(), env_cfg)
    record = lambda s, O: states.append(np.asarray(s, np.float32)) or policy(s, O)
    ut.evaluate(record, paper_tests.episodes("square", 4), 40, seed=0, env_cfg=env_cfg)
    s = np.concatenate(states)
    with torch.no_grad():
        want = torch_actor(torch.as_tensor(s)).numpy()
    diff = float(np.max(np.abs(onboard.actor(weights, float(torch_actor.max_action), s) - want)))
    if not diff <= 1e-5:
        raise UsageError(f"--export: the numpy actor differs from the torch actor by {diff:.3g} on recorded states")
    return {"states": len(s), "max_abs_diff": diff, "on": "the PD's states on 4 square test episodes, 40 steps"}


def training_range(settings: dict):
    """The range the run trained across (a range file's, or a named range), or None (one world)."""
    if "train_range" in settings:
        return settings["train_range"]
    spec = ladder.ranges.RANGES.get(settings["train_cfg"]["fidelity"])
    return None if spec is None else ladder.range_file.as_dict(spec)


def _shown(path: Path) -> str:
    path = path.resolve()
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def measured(run_dir: Path, agent) -> dict:
    """The errors the committed rows measured of this actor, per world and scenario: medians of E_y, E_z (cm)
    over the episodes, the episodes and the exits; the run's own test (nominal) and the studies that
    re-tested it (the range study's held-out worlds; the fidelity study's rungs)."""
    found = {}
    if (run_dir / "episodes.csv").is_file():
        found["nominal"] = (files.read_csv(run_dir / "episodes.csv"), run_dir / "episodes.csv")
    run_dir = run_dir.resolve()
    arms = RESULTS / "ranges" / "arms"
    if run_dir.parent.parent.parent == arms:                  # results/ranges/arms/<arm>/runs/<run>
        arm = run_dir.parent.parent.name
        for table in sorted((RESULTS / "ranges" / "worlds").glob("*.csv")):
            rows = [r for r in rows_starting(table, f"{arm},") if r["agent"] == arm and r["training"] == agent.training
                    and r["seed"] == str(agent.seed)]
            if rows:
                found.setdefault(table.stem, (rows, table))
    grids = [RESULTS / "paper20" / "runs", *(RESULTS / "fidelity" / "arms").glob("*/runs")]
    if run_dir.parent in grids:                               # re-tested by the fidelity study on every rung
        for table in sorted((RESULTS / "fidelity").glob("*/runs.csv")):
            key = f"{run_dir.parent.parent.name}__{run_dir.name}"           # <grid>__<run>
            rows = [r for r in rows_starting(table, f"{key},") if r["run"] == key and r["agent"] == agent.agent]
            if rows:
                found.setdefault(table.parent.name, (rows, table))
    out = {}
    for world, (rows, table) in found.items():
        out[world] = {"source": _shown(table)}
        for scenario in paper_tests.SCENARIOS:
            mine = [r for r in rows if r["scenario"] == scenario]
            if mine:
                out[world][scenario] = {
                    "E_y_cm": round(float(np.median([float(r["E_y"]) for r in mine])), 2),
                    "E_z_cm": round(float(np.median([float(r["E_z"]) for r in mine])), 2),
                    "episodes": len(mine), "exited": sum(int(r["exited"]) for r in mine)}
    return out


def rows_starting(path: Path, prefix: str) -> list:
    """The rows of a CSV whose line starts with `prefix` (its first column), read without parsing the others."""
    with open(path, newline="") as f:
        header = f.readline()
        lines = [line for line in f if line.startswith(prefix)]
    return list(csv.DictReader([header, *lines]))


def render(card: dict) -> str:
    """POLICY.md: the card for a reader."""
    t, s, pd, est = card["training"], card["state"], card["pd"], card["estimator"]
    k, j = s["action_history"], s["state_history"]
    lines = [f"# Policy {t['label']}-{t['training']}-s{t['seed']}", "",
             f"Rendered from `{onboard.CARD_FILE}` (format {card['format']} version {card['version']}); flown by "
             f"`onboard.py` (numpy only). Run `{t['run']}`, trained in the world `{t['world']}`, commit "
             f"{t['commit'] or 'not recorded'}.", "",
             "## In, every tick", "",
             f"Control period {card['control']['dt_s']} s ({card['control']['rate_hz']:g} Hz). Per tick:", "",
             "| input | what | frame | unit |", "|---|---|---|---|"]
    for name, d in card["inputs"].items():
        if isinstance(d, dict):
            lines.append(f"| `{name}` | {d['what']} | {d.get('frame', d.get('sign', ''))} | {d['unit']} |")
    lines += ["", f"Latency: {card['inputs']['latency']}.", "",
              "## The state the actor sees", "",
              f"{len(s['layout'])} float32 values: (y_rel, z_rel, vy_rel, vz_rel) of the estimate, then the last "
              f"{k} actions (c_y, c_z) and the last {j} states, {s['order']}, {s['before_start']} before the start "
              f"(`state.layout` lists each entry).", "",
              f"Estimator (alpha-beta, alpha {est['pos_filter_alpha']}, beta {est['vel_filter_beta']}, "
              f"acceleration EMA {est['acc_filter_alpha']}): {est['update']}.", "",
              "## Out", "",
              f"- y, z: {card['action']['note']} (max {card['action']['max_accel_mps2']} m/s²);",
              f"- x and yaw, the PD: {pd['note']} (d_ref {pd['d_ref_m']} m, kp_x {pd['kp_x']}, kd_x {pd['kd_x']}, "
              f"kp_yaw {pd['kp_yaw']});",
              f"- {card['outputs']['accel_mps2']['what']}; frame: {card['outputs']['accel_mps2']['frame']}. "
              f"Before the first detection: {card['outputs']['before the first detection']}.", "",
              f"Actor: {' → '.join(str(l[0]) for l in card['actor']['layers'])} → 2, ReLU, tanh; the numpy actor "
              f"within {card['actor']['check']['max_abs_diff']:.1e} of the torch actor on "
              f"{card['actor']['check']['states']} recorded states.", ""]
    if t["range"]:
        lines += ["## Trained across this range", "", "| field | low | high |", "|---|---|---|"]
        lines += [f"| {k_} | {v[0]:g} | {v[1]:g} |" if len(v) == 2 and k_ != "detection_rates_hz"
                  else f"| {k_} | {', '.join(f'{x:g}' for x in v)} (a choice) | |" for k_, v in t["range"].items()]
        lines.append("")
    lines += ["## Measured (the committed rows)", ""]
    if card["measured"]:
        lines += ["Medians over the test episodes of E_y, E_z (cm; RMS of the true error), exits of episodes.", "",
                  "| world | fixed E_y / E_z | square E_y / E_z | blinking E_y / E_z | exits | rows |",
                  "|---|---|---|---|---|---|"]
        for world, m in card["measured"].items():
            cells = [f"{m[sc]['E_y_cm']:.2f} / {m[sc]['E_z_cm']:.2f}" if sc in m else "–"
                     for sc in paper_tests.SCENARIOS]
            exits = f"{sum(m[sc]['exited'] for sc in paper_tests.SCENARIOS if sc in m)}/" \
                    f"{sum(m[sc]['episodes'] for sc in paper_tests.SCENARIOS if sc in m)}"
            lines.append(f"| {world} | {' | '.join(cells)} | {exits} | `{m['source']}` |")
    else:
        lines.append("No committed rows of this actor were found.")
    settings = t["settings"]
    lines += ["", "## Settings", "",
              f"Agent {t['agent']}, training {t['training']}, seed {t['seed']}, "
              f"{settings['train_cfg']['total_steps']} env steps, hidden {settings['hidden']}, selected at step "
              f"{t['best_step']}; every setting in `{onboard.CARD_FILE}` (`training.settings`).", ""]
    return "\n".join(lines)


if __name__ == "__main__":
    import argparse
    import sys
    p = argparse.ArgumentParser(description="a run's actor as a policy file and its card (docs/onboard.md)")
    p.add_argument("source", metavar="RUN_OR_ACTOR")
    p.add_argument("--to", required=True, metavar="DIR")
    a = p.parse_args()
    sys.exit(files.run_command(lambda: export_command(a.source, a.to)))
