"""Suite-wide teardown: the optional extras' native objects (AprilTag detectors, PyBullet clients) are freed
while the interpreter is whole, not in its shutdown, where their libraries' destructors may run after the
memory they free is gone."""
import gc
import sys

import pytest


@pytest.fixture(scope="session", autouse=True)
def free_native_objects_at_the_end():
    yield
    detector = sys.modules.get("ladder.detector")
    if detector is not None:
        detector.apriltag_detector.cache_clear()
    gc.collect()
