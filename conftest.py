"""Teardown of the whole suite: the optional extras' native objects (AprilTag detectors) are freed while the
interpreter is whole, not in its shutdown, where their libraries' destructors may run after the memory they
free is gone."""
import gc
import sys


def pytest_unconfigure(config):
    detector = sys.modules.get("ladder.detector")
    if detector is not None:
        detector.apriltag_detector.cache_clear()
    gc.collect()
