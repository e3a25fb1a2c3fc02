"""A non-editable install works: the wheel carries the package data and finds it."""

from __future__ import annotations

import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_wheel_carries_its_data_and_runs_from_site_packages(tmp_path):
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "-q",
            "-w",
            str(tmp_path / "dist"),
            str(ROOT),
        ],
        check=True,
        capture_output=True,
    )
    (wheel,) = (tmp_path / "dist").glob("ecoacc_codegen-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for data in (
        "data/cycles/hwfet.csv",
        "data/cycles/us06.csv",
        "data/cycles/wltc_class3b.csv",
        "data/motors/mc_ac75_efficiency.csv",
        "data/motors/mc_ac75_limits.csv",
        "data/README.md",
    ):
        assert f"ecoacc_codegen/{data}" in names, data
    target = tmp_path / "site"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--no-deps",
            "-q",
            "--target",
            str(target),
            str(wheel),
        ],
        check=True,
        capture_output=True,
    )
    script = (
        "import ecoacc_codegen, sys; from ecoacc_codegen.cli.main import main; "
        "assert 'site' in ecoacc_codegen.__file__, ecoacc_codegen.__file__; "
        "sys.exit(main(['evaluate', '--policy', 'idm', '--cycle', 'us06', '--json', "
        "'--no-oracle']))"
    )
    env = {**os.environ, "PYTHONPATH": str(target)}
    done = subprocess.run(
        [sys.executable, "-c", script], cwd=tmp_path, env=env, capture_output=True, text=True
    )
    assert done.returncode == 0, done.stderr
    assert '"policy": "idm"' in done.stdout
