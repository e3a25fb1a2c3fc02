"""Vehicle, plant and controller models (docs/design.md, "Models").

:func:`build_models` is the one place that turns a config into the models
every later stage uses: the plant (what the simulation charges) and the
fitted controller model (what the controllers optimise and the C code runs).
"""

from __future__ import annotations

from dataclasses import dataclass

from ..config import Config, VehicleConfig
from .controller import ControllerModel, ControllerModelFit, fit_controller_model
from .plant import MotorMap, PlantModel, load_motor_map

__all__ = [
    "ControllerModel",
    "ControllerModelFit",
    "Models",
    "MotorMap",
    "PlantModel",
    "build_models",
]


@dataclass(frozen=True)
class Models:
    """The plant and controller models of one vehicle."""

    vehicle: VehicleConfig
    plant: PlantModel
    controller: ControllerModel


#: the models built in this process, by vehicle and motor (the fit takes about a second)
_BUILT: dict[str, Models] = {}


def build_models(config: Config) -> Models:
    """Load the motor map named by the config and fit the controller model to it, once per
    vehicle and motor in a process (the fit is deterministic, the models frozen; a motor map
    file is read once)."""
    key = repr((config.vehicle, config.motor))
    if key not in _BUILT:
        plant = PlantModel(config.vehicle, load_motor_map(config.motor, config.vehicle))
        fit = fit_controller_model(plant, config.motor.fit_speed_max_mps)
        _BUILT[key] = Models(config.vehicle, plant, ControllerModel(config.vehicle, fit))
    return _BUILT[key]
