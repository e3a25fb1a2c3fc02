"""Other cars than the paper's: their DP controllers keep the benefit, motor data as users
have it, and the vehicle study."""

from __future__ import annotations

import json

import pytest

from ecoacc_codegen.config import Config, config_from_mapping, example_configs, load_config
from ecoacc_codegen.errors import InputDataError
from ecoacc_codegen.model import build_models
from ecoacc_codegen.policies import evaluate
from ecoacc_codegen.studies.vehicles import (
    DEFAULT_VEHICLES,
    Vehicle,
    check_acceptance,
    run_study,
    vehicle_from_file,
    write_study,
)

#: A grid coarse enough for CI (20 m x 2 m/s) with the default discount: a host whose
#: acceleration at speed is below 2 m/s per step could not speed up there on the grid alone.
COARSE_LONG_HORIZON = {"dp": {"gap_step_m": 20.0, "speed_step_mps": 2.0, "tolerance_J": 200.0}}
HEAVY = {"vehicle": {"mass_kg": 2100.0}}


def _merged(*mappings):
    out: dict = {}
    for mapping in mappings:
        for section, values in mapping.items():
            out.setdefault(section, {}).update(values)
    return out


@pytest.mark.slow
def test_a_heavy_cars_dp_controllers_beat_the_front_vehicle_and_idm(tmp_path):
    config = config_from_mapping(_merged(COARSE_LONG_HORIZON, HEAVY))
    result = evaluate(
        ["front", "idm", "dp1", "dp2"],
        ["us06", "hwfet"],
        ["trip"],
        config,
        progress=False,
        artifacts_dir=tmp_path,
        with_oracle=False,
    )
    rows = {(r["policy"], r["cycle"]): r for r in result.rows}
    for cycle in ("us06", "hwfet"):
        front = rows["front", cycle]["km_per_kWh"]
        idm = rows["idm", cycle]["km_per_kWh"]
        for policy in ("dp1", "dp2"):
            row = rows[policy, cycle]
            assert row["km_per_kWh"] > 1.03 * max(front, idm), (policy, cycle, row)
            assert row["collisions"] == 0 and row["gap_violations"] == 0
            assert row["trip_completed"] is True
            assert row["max_gap_m"] > 300.0  # it uses the gap, not only close following


def test_the_mc_ac59_car_ships_and_loads():
    assert "mc_ac59_1300kg" in example_configs()
    config = load_config("builtin:mc_ac59_1300kg")
    assert config.vehicle.mass_kg == 1300.0 and config.vehicle.gear_ratio == 6.8
    fit = build_models(config).controller.fit
    assert fit.motor_top_speed_mps == pytest.approx(8000 * 2 * 3.141592653589793 / 60 * 0.326 / 6.8)
    assert fit.force_bar_N == pytest.approx(190 * 6.8 / 0.326)


def _motor_files(tmp_path, speed_factor=1.0, torque_factor=1.0, eff_factor=1.0):
    from importlib import resources

    base = resources.files("ecoacc_codegen") / "data" / "motors"
    eff = base.joinpath("mc_ac75_efficiency.csv").read_text().splitlines()
    lim = base.joinpath("mc_ac75_limits.csv").read_text().splitlines()
    eff_rows = [eff[0]] + [
        f"{float(s) * speed_factor},{t},{float(e) * eff_factor}"
        for s, t, e in (line.split(",") for line in eff[1:])
    ]
    lim_rows = [lim[0]] + [
        f"{float(s) * speed_factor},{float(a) * torque_factor},{float(b) * torque_factor}"
        for s, a, b in (line.split(",") for line in lim[1:])
    ]
    (tmp_path / "eff.csv").write_text("\n".join(eff_rows) + "\n")
    (tmp_path / "lim.csv").write_text("\n".join(lim_rows) + "\n")
    return {
        "motor": {
            "efficiency_map": str(tmp_path / "eff.csv"),
            "torque_limits": str(tmp_path / "lim.csv"),
        }
    }


@pytest.mark.parametrize(
    "factors, message",
    [
        ({"speed_factor": 2 * 3.141592653589793 / 60}, "is it in rad/s?"),
        ({"torque_factor": 1e-3}, "in another unit (kN m, N cm)?"),
        ({"eff_factor": 100.0}, "not in percent"),
    ],
)
def test_motor_data_in_the_wrong_unit_is_one_clear_error(tmp_path, factors, message):
    config = config_from_mapping(_motor_files(tmp_path, **factors))
    with pytest.raises(
        InputDataError, match=message.replace("?", r"\?").replace("(", r"\(").replace(")", r"\)")
    ):
        build_models(config)


def test_a_zero_torque_limit_below_the_top_speed_is_refused(tmp_path):
    config = config_from_mapping(_motor_files(tmp_path))
    lim = (tmp_path / "lim.csv").read_text().splitlines()
    lim[1] = lim[1].split(",")[0] + ",0,0"  # zero at the first speed: refused
    (tmp_path / "lim.csv").write_text("\n".join(lim) + "\n")
    with pytest.raises(InputDataError, match="may be 0 at the top speed"):
        build_models(config)


def test_a_vehicle_file_becomes_its_overrides(write_file):
    path = write_file("[vehicle]\nmass_kg = 1850.0\n", "car.toml")
    vehicle = vehicle_from_file(str(path))
    assert vehicle.name == "car" and vehicle.overrides == {"vehicle": {"mass_kg": 1850.0}}
    assert vehicle.config(Config()).vehicle.mass_kg == 1850.0
    assert len(DEFAULT_VEHICLES) == 7


@pytest.mark.slow
def test_the_vehicle_study_writes_its_table_and_figure_and_checks_the_rule(tmp_path):
    base = config_from_mapping(
        {
            "dp": {
                "gap_step_m": 40.0,
                "speed_step_mps": 2.0,
                "discount": 0.99,
                "tolerance_J": 50.0,
                "evaluation_sweeps": 15,
            },
            "oracle": {"gap_step_m": 20.0, "speed_step_mps": 2.0},
        }
    )
    vehicles = [Vehicle("light", {"vehicle": {"mass_kg": 1300.0}}), Vehicle("heavy", HEAVY)]
    results = run_study(
        vehicles, base, ["us06"], tmp_path / "out", tmp_path / "art", progress=False
    )
    paths = write_study(results, tmp_path / "out")
    text = paths["markdown"].read_text()
    assert "| light |" in text and "| heavy |" in text and "## Paper protocol" in text
    assert paths["figure"].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    data = json.loads(paths["json"].read_text())
    assert len(data["vehicles"]) == 2
    assert [f.__dict__ for f in check_acceptance(results)] == data["findings"]
    again = run_study(vehicles, base, ["us06"], tmp_path / "out", tmp_path / "art", progress=False)
    assert [r.rows for r in again] == [r.rows for r in results]  # read back, not rerun
