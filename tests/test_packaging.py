"""The wheel built from the repository carries kernels/ and apps/ as r2live_ti subpackages."""
from __future__ import annotations

import subprocess
import sys
import zipfile

import pytest

from conftest import REPO_ROOT


@pytest.mark.slow
def test_wheel_maps_kernels_and_apps_into_the_package(tmp_path):
    p = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                        "-w", str(tmp_path), str(REPO_ROOT)], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    wheels = list(tmp_path.glob("r2live_ti-*.whl"))
    assert len(wheels) == 1
    names = set(zipfile.ZipFile(wheels[0]).namelist())
    for required in ("r2live_ti/__init__.py", "r2live_ti/kernels/__init__.py", "r2live_ti/apps/mapper/cli.py",
                     "r2live_ti/config.py", "r2live_ti/io/sources/base.py"):
        assert required in names, required
    assert not any(n.startswith(("kernels/", "apps/", "tests/")) for n in names)
    entry = [n for n in names if n.endswith("entry_points.txt")]
    assert entry and "r2live-mapper = r2live_ti.apps.mapper.cli:entry" in zipfile.ZipFile(wheels[0]).read(entry[0]).decode()
