"""A user's range from a JSON file: the fields of `ranges.Ranges`, checked before anything trains.

    {"tau_attitude_s": [0.15, 0.25], "latency_s": [0.03, 0.12], "detection_rates_hz": [10, 5]}

Every field of `Ranges` may be given; one left out keeps its default (the project's range), and the
whole range read is what a run records (`as_dict`, in its meta.json: settings "train_range").  Each
field is checked as `Ranges` checks it, and more strictly: a known key, a pair [low, high] of finite
numbers (not true/false, not strings) with 0 <= low <= high, a time constant's low above 0, the
detection rates a non-empty list of rates that divide the 10 Hz control rate.  A bad file raises one
`RangeFileError` (a ValueError) naming the file and the field.  `ladder.world(path)` reads a path
ending in .json this way; the world is named by the path as given (TrainConfig.fidelity).
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import ladder.fidelity as fd
from ladder.ranges import Ranges

PAIRS = tuple(f.name for f in dataclasses.fields(Ranges) if f.name != "detection_rates_hz")
TIME_CONSTANTS = ("tau_attitude_s", "tau_thrust_s", "gust_tau_s")
CONTROL_DT_S = 0.1                       # uavtrack.EnvConfig.dt_s: the rate a detection rate must divide


class RangeFileError(ValueError):
    """A range file that cannot be read or holds a bad field; the message names the file and the field."""


def is_range_file(spec) -> bool:
    """Whether `spec` names a range file (a str or path ending in .json)."""
    return isinstance(spec, (str, Path)) and str(spec).lower().endswith(".json")


def read(path) -> Ranges:
    """The Ranges of a JSON file (the fields of Ranges; a field left out keeps its default)."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise RangeFileError(f"range file {path} cannot be read ({e.strerror or type(e).__name__})") from None
    try:
        values = json.loads(text)
    except json.JSONDecodeError as e:
        raise RangeFileError(f"range file {path} is not JSON (line {e.lineno}: {e.msg})") from None
    return from_dict(values, f"range file {path}")


def from_dict(values, where: str = "range") -> Ranges:
    """Ranges from a dict of its fields (JSON's lists for tuples), checked field by field; `where`
    names the source in the one error a bad field raises."""
    if not isinstance(values, dict):
        raise RangeFileError(f"{where} must hold one JSON object of range fields, got {type(values).__name__}")
    known = [f.name for f in dataclasses.fields(Ranges)]
    for key in values:
        if key not in known:
            raise RangeFileError(f"{where}: unknown field {key!r} (the fields: {', '.join(known)})")
    out = {}
    for key, value in values.items():
        if key == "detection_rates_hz":
            out[key] = _rates(value, f"{where}: field detection_rates_hz")
        else:
            out[key] = _pair(value, f"{where}: field {key}", key in TIME_CONSTANTS)
    return Ranges(**out)


def as_dict(spec: Ranges) -> dict:
    """A Ranges as the JSON object a range file holds (every field)."""
    return json.loads(json.dumps(dataclasses.asdict(spec)))


def _number(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _pair(value, what: str, time_constant: bool) -> tuple:
    if not (isinstance(value, list) and len(value) == 2 and all(_number(x) for x in value)):
        raise RangeFileError(f"{what} must be a pair [low, high] of finite numbers, got {json.dumps(value)}")
    lo, hi = float(value[0]), float(value[1])
    if not 0 <= lo <= hi:
        raise RangeFileError(f"{what} must have 0 <= low <= high, got {json.dumps(value)}")
    if time_constant and lo <= 0:
        raise RangeFileError(f"{what} is a time constant: its low must be above 0 s, got {json.dumps(value)}")
    return lo, hi


def _rates(value, what: str) -> tuple:
    if not (isinstance(value, list) and value and all(_number(x) and x > 0 for x in value)):
        raise RangeFileError(f"{what} must be a non-empty list of positive rates in Hz, got {json.dumps(value)}")
    for rate in value:
        try:
            fd.frame_period_steps(float(rate), CONTROL_DT_S)
        except ValueError:
            raise RangeFileError(f"{what}: {rate} Hz does not divide the {1 / CONTROL_DT_S:g} Hz control rate "
                                 f"(use 10, 5, 2.5, 2, ...)") from None
    return tuple(float(r) for r in value)
