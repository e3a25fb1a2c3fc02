"""The scenario timeline shared by the software loop and the HiL plant: events on the
control grid, the front car, the measurement and the verdicts, without any controller."""

from __future__ import annotations

import math

import pytest

from ecoacc_codegen.config import Config
from ecoacc_codegen.model import build_models
from ecoacc_codegen.scenarios.spec import scenario_from_mapping
from ecoacc_codegen.scenarios.timeline import FrontCar, Timeline


@pytest.fixture(scope="module")
def models():
    return build_models(Config())


def timeline(models, events=(), noise=None, delay_s=0.0, speed=20.0, duration=20.0, gap=40.0):
    raw = {
        "trace": {"speed_mps": speed, "duration_s": duration},
        "event": list(events),
        "measurement_delay_s": delay_s,
    }
    if noise is not None:
        raw["noise"] = noise
    return Timeline(scenario_from_mapping(raw, "t.toml"), models, 1.0, gap)


def drive(tl: Timeline, host_speed_mps: float = 20.0):
    """The samples of a host at a constant speed (the timeline knows nothing of controllers)."""
    samples, x = [], 0.0
    for k in range(tl.steps):
        samples.append(tl.sense(k, x, host_speed_mps))
        tl.advance(k)
        x += host_speed_mps
    return samples


def test_without_events_the_front_car_drives_the_trace_and_is_measured_exactly(models):
    samples = drive(timeline(models))
    assert len(samples) == 21
    assert all(s.gap_m == pytest.approx(40.0) and s.front_speed_mps == 20.0 for s in samples)
    assert all(s.valid and s.measured_gap_m == s.gap_m for s in samples)


def test_a_cut_in_replaces_the_front_car_at_its_step_and_records_a_verdict(models):
    cut_in = {"kind": "cut_in", "time_s": 5.0, "gap_m": 12.0, "speed_mps": 15.0}
    tl = timeline(models, [cut_in])
    samples = drive(tl)
    assert samples[4].gap_m == pytest.approx(40.0)
    assert samples[5].gap_m == pytest.approx(12.0) and samples[5].front_speed_mps == 15.0
    assert samples[6].gap_m == pytest.approx(7.0)  # closing at 5 m/s on a constant car
    assert tl.verdicts == [True] and tl.avoidable() is True


def test_a_cut_out_to_nobody_is_no_car_and_not_valid(models):
    samples = drive(timeline(models, [{"kind": "cut_out", "time_s": 3.0}]))
    assert samples[2].valid and not any(s.valid for s in samples[3:])
    assert all(math.isnan(s.gap_m) and math.isnan(s.front_speed_mps) for s in samples[3:])
    assert all(s.measured_gap_m == samples[2].measured_gap_m for s in samples[3:])


def test_a_dropout_is_not_valid_for_its_duration_and_repeats_the_last_values(models):
    samples = drive(timeline(models, [{"kind": "dropout", "time_s": 4.0, "duration_s": 3.0}]))
    assert [s.valid for s in samples[2:9]] == [True, True, False, False, False, True, True]
    assert all(s.gap_m == pytest.approx(40.0) for s in samples)  # the truth goes on


def test_a_brake_event_brakes_the_front_car_to_its_floor(models):
    brake = {"kind": "brake", "time_s": 2.0, "decel_mps2": 3.0, "to_speed_mps": 10.0}
    tl = timeline(models, [brake])
    speeds = [s.front_speed_mps for s in drive(tl)]
    assert speeds[:7] == pytest.approx([20.0, 20.0, 20.0, 17.0, 14.0, 11.0, 10.0])
    assert tl.verdicts == [True]


def test_the_measurement_is_delayed_whole_steps_and_noise_is_seeded(models):
    cut_in = {"kind": "cut_in", "time_s": 5.0, "gap_m": 12.0, "speed_mps": 20.0}
    samples = drive(timeline(models, [cut_in], delay_s=2.0))
    assert samples[6].measured_gap_m == pytest.approx(40.0)
    assert samples[7].measured_gap_m == pytest.approx(12.0)
    noisy = [drive(timeline(models, noise={"seed": 3})) for _ in range(2)]
    gaps = [[s.measured_gap_m for s in run] for run in noisy]
    assert gaps[0] == gaps[1] and len(set(gaps[0])) > 10


def test_a_braking_front_car_covers_the_exact_distance():
    car = FrontCar(0.0, 5.0, mode="brake", decel_mps2=4.0, floor_mps=0.0)
    car.advance(0.0, 2.0)  # stops after 1.25 s: 5 * 1.25 / 2
    assert car.speed_mps == 0.0 and car.position_m == pytest.approx(3.125)
