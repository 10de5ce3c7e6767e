"""The fidelity ladder: worlds that depart from the paper's, for `uavtrack.TrackingEnv(world=)`.

Nothing of the paper's method imports this package; it plugs its worlds into the env from outside.

    import ladder
    env_world = ladder.world("latency_100ms")       # any name of ladder.names(), a Fidelity, a Randomised

  * fidelity.py: `Fidelity` (each departure in SI units, with its source), the rungs `RUNGS`, the
    pick among rungs `RANDOMISED`, and the formulas;
  * worlds.py: the perturbation processes and `World`, a rung as TrackingEnv's world;
  * ranges.py: worlds known only as a range, one drawn per episode (`RANGES`);
  * detector.py: a real AprilTag detector behind the camera (optional extras);
  * engine.py: a rigid-body engine (PyFlyt) as the airframe (optional extras).

`world(name)` is the one place a name becomes a world, so every face that takes a world by name
(paper_tests.score's fidelity=, UAVTrack-v0's fidelity=, --train-fidelity, the studies) takes the
same names.  Without the extras the detector's and the engine's names raise ImportError naming
the install command.
"""
from __future__ import annotations

import ladder.fidelity as fd
import ladder.range_file as range_file
import ladder.ranges as ranges
from ladder.worlds import World

DETECTOR = "detector_apriltag"                  # the camera model replaced by AprilTag 3 on rendered frames
ENGINES = {"engine_matched": "matched",         # PyFlyt QuadX, its attitude loop set to the model's lag
           "engine_stock": "stock"}             # PyFlyt QuadX at its stock gains (about a 0.5 s attitude lag)


def names() -> tuple:
    """Every world's name."""
    return (*fd.RUNGS, "randomised", *ranges.RANGES, DETECTOR, *ENGINES)


def world(spec) -> World:
    """The world of `spec`: a World (itself), a name (names()), a fidelity.Fidelity, a fidelity.Randomised,
    a ranges.Ranges or a range file (a path ending in .json, range_file.read; the world named by the path).
    A bad name raises ValueError listing the names; a bad range file, one naming the file and the field."""
    if isinstance(spec, World) or (hasattr(spec, "build") and hasattr(spec, "streams")):
        return spec
    if range_file.is_range_file(spec):
        return World(range_file.read(spec), str(spec))
    if isinstance(spec, fd.Fidelity):
        name = next((k for k, v in fd.RUNGS.items() if v == spec), "custom")
        return World(spec, name)
    if isinstance(spec, fd.Randomised):
        return World(spec, "randomised" if spec == fd.RANDOMISED else "randomised-custom")
    if isinstance(spec, ranges.Ranges):
        return World(spec, next((k for k, v in ranges.RANGES.items() if v == spec), "ranges-custom"))
    if isinstance(spec, str):
        if spec in fd.RUNGS or spec == "randomised":
            return World(fd.resolve(spec), spec)
        if spec in ranges.RANGES:
            return World(ranges.RANGES[spec], spec)
        if spec == DETECTOR:
            import ladder.detector as detector
            return World(fd.NOMINAL, spec, detector=detector.AprilTagCamera())
        if spec in ENGINES:
            import ladder.engine as engine
            engine.require_engine()              # a missing extra stops here, naming the install command
            setting = ENGINES[spec]
            return World(fd.NOMINAL, spec, airframe=lambda: engine.Engine(setting, seed=engine.WORLD_SEED).step)
    raise ValueError(f"unknown world {spec!r}: use a ladder.World, a fidelity.Fidelity or one of {', '.join(names())}")
