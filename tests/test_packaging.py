"""A non-editable install works: from a wheel installed outside the checkout, the export
gives generated/ byte for byte, the HiL finds its DBC, evaluate and the main job run."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
GENERATED = ROOT / "generated"
#: the DP table is solved once for the whole suite here (untracked, like the checkout's own)
ARTIFACTS = ROOT / "artifacts"


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    dist = tmp_path_factory.mktemp("dist")
    cmd = [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(dist), str(ROOT)]
    subprocess.run(cmd, check=True, capture_output=True)
    (path,) = dist.glob("ecoacc_codegen-*.whl")
    return path


@pytest.fixture(scope="module")
def site(wheel, tmp_path_factory) -> Path:
    """The wheel installed into a folder of its own (the environment's packages beside it)."""
    target = tmp_path_factory.mktemp("site")
    cmd = [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target)]
    subprocess.run([*cmd, str(wheel)], check=True, capture_output=True)
    return target


def run_installed(site: Path, cwd: Path, *argv: str) -> subprocess.CompletedProcess:
    """``python -m ecoacc_codegen ARGV`` (or ``-c`` code) from the installed copy, in cwd."""
    env = {**os.environ, "PYTHONPATH": str(site)}
    return subprocess.run(
        [sys.executable, *argv], cwd=cwd, env=env, capture_output=True, text=True, timeout=3000
    )


def _digest(folder: Path, names) -> dict[str, str]:
    return {n: hashlib.sha256((folder / n).read_bytes()).hexdigest() for n in sorted(names)}


@pytest.mark.slow
def test_the_wheel_carries_templates_dbc_data_licence_and_types(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    templates = {p.name for p in (ROOT / "templates").iterdir() if p.is_file()}
    for name in templates:
        assert f"ecoacc_codegen/templates/{name}" in names, name
    for data in (
        "dbc/ecoacc.dbc",
        "py.typed",
        "data/cycles/hwfet.csv",
        "data/motors/mc_ac59_limits.csv",
        "data/vehicles/mc_ac59_1300kg.toml",
        "data/scenarios/brake_mid_stop_2_5.toml",
        "data/README.md",
        "hil/uml_xstate_shim.c",
    ):
        assert f"ecoacc_codegen/{data}" in names, data
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    metadata = next(n for n in names if n.endswith(".dist-info/METADATA"))
    assert "License-Expression: Apache-2.0" in zipfile.ZipFile(wheel).read(metadata).decode()


@pytest.mark.slow
def test_the_installed_export_is_generated_byte_for_byte(site, tmp_path):
    code = (
        "import sys; from ecoacc_codegen.cli.export_cmd import main; "
        f"sys.exit(main(['--out', 'fresh', '--artifacts', {str(ARTIFACTS)!r}]))"
    )
    done = run_installed(site, tmp_path, "-c", code)
    assert done.returncode == 0, done.stderr[-3000:]
    listed = {*json.loads((GENERATED / "manifest.json").read_text())["files"], "manifest.json"}
    assert _digest(tmp_path / "fresh", listed) == _digest(GENERATED, listed)


@pytest.mark.slow
def test_the_installed_hil_finds_its_dbc_and_evaluate_runs(site, tmp_path):
    done = run_installed(site, tmp_path, "-m", "ecoacc_codegen", "hil", "--help")
    assert done.returncode == 0 and "--inject" in done.stdout
    code = (
        "from ecoacc_codegen.can.layout import CanLayout; from ecoacc_codegen import resources; "
        "layout = CanLayout(); print(resources.dbc_path(), resources.package_dir(), "
        "layout.state.frame_id)"
    )
    done = run_installed(site, tmp_path, "-c", code)
    assert done.returncode == 0, done.stderr
    dbc, package, frame_id = done.stdout.split()
    assert dbc.startswith(str(site)) and package.startswith(str(site)) and int(frame_id) > 0
    argv = ["-m", "ecoacc_codegen", "evaluate", "--policy", "idm", "--cycle", "us06"]
    done = run_installed(site, tmp_path, *argv, "--json", "--no-oracle")
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["policy"] == "idm"


@pytest.mark.slow
def test_the_installed_main_job_runs_and_hashes_its_own_files(site, tmp_path):
    argv = ["-m", "ecoacc_codegen", "pipeline", "--no-hil", "--no-footprint", "--cycle", "us06"]
    argv += ["--out", "results", "--artifacts", str(ARTIFACTS), "--generated", "generated"]
    done = run_installed(site, tmp_path, *argv)
    assert done.returncode == 0, (done.stdout[-2000:], done.stderr[-2000:])
    assert (tmp_path / "results" / "report.md").is_file()
    code = (
        "from ecoacc_codegen import resources; "
        "print(resources.package_dir(), resources.templates_dir(), resources.in_checkout())"
    )
    package, templates, in_checkout = run_installed(site, tmp_path, "-c", code).stdout.split()
    assert package.startswith(str(site)) and templates.startswith(str(site))
    assert in_checkout == "False"  # the toolkit hash covers the installed files


@pytest.mark.slow
def test_a_missing_template_folder_is_one_error_line(site, tmp_path):
    broken = tmp_path / "broken"
    shutil.copytree(site / "ecoacc_codegen", broken / "ecoacc_codegen")
    shutil.rmtree(broken / "ecoacc_codegen" / "templates")
    code = (
        "import sys; from ecoacc_codegen.cli.export_cmd import main; "
        "sys.exit(main(['--policy', 'dqn', '--out', 'x', '--no-closed-loop']))"
    )
    done = run_installed(broken, tmp_path, "-c", code)
    assert done.returncode == 2
    assert done.stderr.count("\n") == 1 and "templates missing from this installation" in (
        done.stderr
    )
