"""Shared fixtures.  YADE tests: a missing yade is a skip on a laptop, a failure in CI."""
from __future__ import annotations

import gma  # noqa: F401  (first: it pins numpy's and OpenBLAS's CPU kernels before they load)

import os
import shutil
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
SCENES = REPO / "scenes"


def require_yade() -> str:
    """Path of the yade executable; fails the test in CI (CI=true) when it is missing."""
    exe = shutil.which("yade")
    if exe:
        return exe
    msg = "yade is not installed (apt-get install yade, or `make setup`)"
    if os.environ.get("CI"):
        pytest.fail(msg + ": in CI a missing yade is a failure, not a skip")
    pytest.skip(msg)


@pytest.fixture
def yade_exe() -> str:
    return require_yade()


@pytest.fixture(scope="session")
def tiny_scene():
    from gma.scene import load
    return load(SCENES / "tiny.toml")


@pytest.fixture(scope="session")
def tiny_packing(tiny_scene):
    from gma.packing import packing_for_scene
    return packing_for_scene(tiny_scene)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """In CI a skipped YADE test counts as failed, whatever skipped it."""
    outcome = yield
    report = outcome.get_result()
    # an expected failure (xfail, with its reason) is reported as such, not as a skip
    if os.environ.get("CI") and report.skipped and item.get_closest_marker("yade") \
            and not hasattr(report, "wasxfail"):
        report.outcome = "failed"
        report.longrepr = f"{item.nodeid}: a YADE test was skipped in CI ({report.longrepr})"
