"""Shared fixtures: Taichi on the CPU (initialised once per session) and the shared recordings."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "0")
# the estimator's matrices are small (<= ~160x160): threaded BLAS only spins against Taichi's
# threads (one 157x157 Cholesky took 0.9 s instead of < 1 ms on 2 busy cores); set before numpy loads
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


@pytest.fixture(scope="session")
def ti_cpu():
    """Taichi initialised on the CPU backend (the only place tests call ti.init)."""
    from r2live_ti import runtime

    return runtime.init("cpu")


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """../shared/data beside the repository; tests that need it skip when it is absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared recordings not found at {SHARED_DATA} (they live beside the repository)")
    return SHARED_DATA


@pytest.fixture(scope="session")
def demo_recording(tmp_path_factory, ti_cpu) -> Path:
    """A short seeded simulation of the demo world (8 s: 2 s at rest, then walking), shared by
    the end-to-end tests so CI simulates it once."""
    from r2live_ti.sim import simulate

    path = tmp_path_factory.mktemp("sim") / "demo8.mcap"
    simulate("demo", path, seed=3, duration_s=8.0, compressed_images=True)
    return path
