"""The gap-window study: the grids follow the window, every controller and window has its
row, the oracle bounds the controllers, the runs stay inside their window, and the CLI."""

from __future__ import annotations

import json
import math

import pytest
from coarse_config import COARSE, TINY_ADP

from ecoacc_codegen.cli.main import main
from ecoacc_codegen.config import Config, config_from_mapping, load_config
from ecoacc_codegen.errors import ConfigError
from ecoacc_codegen.studies.gap_window import (
    LEARNED,
    StudyOptions,
    check_gaps,
    check_learned,
    parse_gaps,
    run_study,
    window_config,
    write_study,
)

POLICIES = ("front", "idm", "dp1", "dp2", "oracle")
WINDOWS_M = (60.0, 120.0)


CYCLE = "hwfet"


@pytest.fixture(scope="module")
def artifacts(tmp_path_factory):
    """One artifacts folder for the module: the CLI test reuses the study test's tables."""
    return tmp_path_factory.mktemp("artifacts")


def _hwfet_file(write_file, mapping, name: str):
    """``mapping`` as a TOML file, its DP table fitted to HWFET alone."""
    lines = []
    for section, values in mapping.items():
        lines.append(f"[{section}]")
        lines += [f"{k} = {v!r}" for k, v in values.items()]
        if section == "dp":
            lines.append(f'train_cycles = ["{CYCLE}"]')
    return write_file("\n".join(lines) + "\n", name)


@pytest.fixture
def coarse_file(write_file):
    """COARSE as a TOML file, its DP table fitted to HWFET alone."""
    return _hwfet_file(write_file, COARSE, "coarse.toml")


def test_the_grids_follow_the_window_on_the_default_car():
    base = Config()
    steps = {g: window_config(base, g) for g in (50.0, 150.0, 300.0, 2000.0)}
    assert [steps[g].dp.gap_step_m for g in steps] == [1.0, 2.5, 5.0, 10.0]
    assert [steps[g].oracle.gap_step_m for g in steps] == [1.0, 1.5, 3.0, 5.0]
    assert all(c.constraints.gap_max_m == g for g, c in steps.items())
    assert steps[300.0].dp.solver == "accelerated" and steps[300.0].dp.evaluation_sweeps == 20
    kept = window_config(base, 300.0, fast_dp=False).dp
    assert (kept.solver, kept.evaluation_sweeps) == (base.dp.solver, base.dp.evaluation_sweeps)


@pytest.mark.parametrize(
    "gaps, message",
    [([-100.0], "below the initial gap 50 m"), ([30.0, 300.0], "30 m is below"), ([], "at least")],
)
def test_bad_windows_are_refused(gaps, message):
    with pytest.raises(ConfigError, match=message):
        check_gaps(gaps, Config())


def test_windows_are_parsed_sorted_and_unique():
    assert check_gaps(parse_gaps("300, 50,300"), Config()) == [50.0, 300.0]
    with pytest.raises(ConfigError, match="'x' is not a gap in metres"):
        parse_gaps("50,x")
    with pytest.raises(ConfigError):
        check_gaps([math.nan], Config())


@pytest.mark.slow
def test_the_study_bounds_every_controller_by_its_windows_oracle(tmp_path, coarse_file, artifacts):
    base = load_config(coarse_file)
    options = StudyOptions(cycles=(CYCLE,))
    seen = []
    results = run_study(
        base,
        WINDOWS_M,
        options,
        tmp_path / "out",
        artifacts,
        progress=False,
        on_window=lambda r, reused: seen.append((r.gap_max_m, reused)),
    )
    assert seen == [(60.0, False), (120.0, False)]
    for result in results:
        assert sorted(r["policy"] for r in result.rows) == sorted(POLICIES)
        assert 0.0 < result.dp_feasible_share < 1.0
        oracle = result.row("oracle", CYCLE)
        for policy in ("idm", "dp1", "dp2"):
            row = result.row(policy, CYCLE)
            assert row["ratio_vs_front_pct"] <= oracle["ratio_vs_front_pct"] + 0.2, row
            assert row["collisions"] == 0 and row["trip_completed"] is True, row
            if policy != "idm":  # IDM does not know the window
                assert row["max_gap_m"] <= result.gap_max_m, row
                assert row["gap_violations"] == 0, row
    paths = write_study(results, options, str(coarse_file), tmp_path / "out")
    data = json.loads(paths["json"].read_text())
    assert [w["gap_max_m"] for w in data["windows"]] == list(WINDOWS_M)
    assert data["left_out"] == list(LEARNED)
    assert "| 120 | 2 / 1.2 | dp2 |" in paths["markdown"].read_text()
    assert paths["figure"].read_bytes()[:4] == b"\x89PNG"
    again = run_study(base, WINDOWS_M, options, tmp_path / "out", artifacts, False)
    assert [r.rows for r in again] == [r.rows for r in results]  # read back, not rerun


@pytest.mark.slow
def test_the_cli_writes_the_json_and_refuses_bad_gaps_in_one_line(
    tmp_path, capsys, coarse_file, artifacts
):
    out = tmp_path / "study"
    argv = ["study", "gap-window", "--config", str(coarse_file), "--cycle", CYCLE]
    argv += ["--artifacts", str(artifacts), "--out", str(out)]
    assert main([*argv, "--gaps", "60"]) == 0
    captured = capsys.readouterr()
    assert f"gap window 60 m: dp2 {CYCLE}" in captured.err
    data = json.loads((out / "gap_window.json").read_text())
    assert {r["policy"] for r in data["windows"][0]["rows"]} == set(POLICIES)
    for bad in ("-50", "10,300", "abc"):
        assert main([*argv, "--gaps", bad]) != 0
        err = capsys.readouterr().err.strip()
        assert err.startswith("ecoacc: error: --gaps:") and "\n" not in err, err


def test_a_base_configs_own_steps_cap_the_windows_grids():
    base = config_from_mapping({"dp": {"gap_step_m": 2.0}, "oracle": {"gap_step_m": 1.0}})
    config = window_config(base, 300.0)
    assert (config.dp.gap_step_m, config.oracle.gap_step_m) == (2.0, 1.0)


@pytest.mark.slow
def test_a_learned_controller_is_trained_per_window_and_bounded_by_its_oracle(tmp_path, write_file):
    """--learned adp: each window trains its own network (none ships for these tables),
    drives it beside the DP controllers, and names the learned controllers it left out."""
    base = load_config(_hwfet_file(write_file, TINY_ADP, "tiny_adp.toml"))
    options = StudyOptions(cycles=(CYCLE,), learned=("adp",))
    artifacts = tmp_path / "art"
    results = run_study(base, (120.0,), options, tmp_path / "out", artifacts, progress=False)
    (result,) = results
    assert sorted(r["policy"] for r in result.rows) == sorted((*POLICIES, "adp"))
    assert len(list((artifacts / "adp").glob("value_net-*.onnx"))) == 1
    adp, oracle = result.row("adp", CYCLE), result.row("oracle", CYCLE)
    assert adp["collisions"] == 0 and adp["trip_completed"] is True, adp
    assert adp["ratio_vs_front_pct"] <= oracle["ratio_vs_front_pct"] + 0.2, adp
    paths = write_study(results, options, "tiny_adp.toml", tmp_path / "out")
    data = json.loads(paths["json"].read_text())
    assert data["left_out"] == ["dqn", "ddpg"] and "adp" in data["policies"]
    text = paths["markdown"].read_text()
    assert "| 120 | 2 / 1.2 | adp |" in text and "Not in this study: dqn, ddpg" in text
    plain = StudyOptions(cycles=(CYCLE,))
    assert plain.policies == POLICIES and plain.left_out == LEARNED


def test_an_unknown_learned_controller_is_refused():
    assert check_learned(["ddpg", "adp"]) == ("adp", "ddpg")
    with pytest.raises(ConfigError, match="--learned: 'dp2' is not a learned controller"):
        check_learned(["dp2"])
