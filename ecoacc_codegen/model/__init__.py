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


def build_models(config: Config) -> Models:
    """Load the motor map named by the config and fit the controller model to it."""
    plant = PlantModel(config.vehicle, load_motor_map(config.motor, config.vehicle))
    fit = fit_controller_model(plant, config.motor.fit_speed_max_mps)
    return Models(config.vehicle, plant, ControllerModel(config.vehicle, fit))
