"""Teardown of the whole suite.  With the optional extras loaded (PyBullet, AprilTag, OpenCV, numba), the
interpreter's shutdown can abort in a native destructor (glibc: "malloc(): mismatching next->prev_size")
after every test has run and the summary is printed, turning a passing run into exit 134.  So the
extras' cached detectors are freed while the interpreter is whole, and the process then ends with
pytest's own exit status, without the shutdown (os._exit, after flushing the output)."""
import gc
import os
import sys

_status = {}


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    _status["code"] = int(exitstatus)


def pytest_unconfigure(config):
    detector = sys.modules.get("ladder.detector")
    if detector is not None:
        detector.apriltag_detector.cache_clear()
    gc.collect()
    if "code" in _status and any(m in sys.modules for m in ("pybullet", "pupil_apriltags", "cv2", "numba")):
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(_status["code"])
