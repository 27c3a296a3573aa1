"""Shared test fixtures."""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

import pytest
from hypothesis import settings

os.environ.setdefault("MUJOCO_GL", "egl")

# Property tests draw the same examples every run, so a run's outcome does not depend on chance (CI
# lands only green runs). ACTIVESCREW_HYPOTHESIS=explore draws new examples each run to look for new
# failures; fix what it finds and add the example as a plain test.
settings.register_profile("reproducible", derandomize=True)
settings.register_profile("explore", derandomize=False)
settings.load_profile("explore" if os.environ.get("ACTIVESCREW_HYPOTHESIS") == "explore" else "reproducible")

REPO = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    """../shared/data beside the checkout (CI lays a copy of shared/ beside its clone)."""
    for candidate in (REPO.parent / "shared" / "data", REPO / "shared" / "data"):
        if candidate.is_dir():
            return candidate
    pytest.skip("shared/data is not beside this checkout")
    raise AssertionError("unreachable")


@pytest.fixture
def one_torch_thread():
    """torch on one thread for the test (bit-for-bit comparisons of training runs), restored after."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    return shared_data_dir()


def netns_problem() -> str | None:
    """Why a loopback-only network namespace (``unshare -n``) cannot be made here; None when it can."""
    for tool in ("unshare", "ip"):
        if shutil.which(tool) is None:
            return f"`{tool}` not found: cannot make a loopback-only network namespace"
    probe = subprocess.run(
        ["unshare", "-n", "sh", "-c", "ip link set lo up"], capture_output=True, text=True, timeout=20
    )
    if probe.returncode != 0:
        return f"cannot make a network namespace (unshare -n; needs root): {probe.stderr.strip()}"
    return None


@pytest.fixture
def mapping_benchmark():
    """benchmarks/mapping.py loaded as a module, to call its ``main`` with ``run_pack`` replaced."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("mapping_benchmark", REPO / "benchmarks" / "mapping.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module
