"""Driving an exported FMU through FMPy: one instance as a simulator policy, and the closed-loop
check that it gives the software loop's commands (the exported C through ctypes) bit for bit."""

from __future__ import annotations

import ctypes
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from ..config import Config
from ..cycles import load_cycle
from ..model import Models
from ..simulation.policy import MotorBrake
from ..simulation.simulator import simulate
from .cbinding import ExportedC

#: the trajectory columns compared bit for bit (commands per step, states per sample)
COMPARED = ("motor_force_N", "brake_force_N", "speed_mps", "gap_m")


class FmuInstance:
    """One instance of an FMU through FMPy's low-level calls; log messages are kept."""

    def __init__(self, fmu: Path, unzip_dir: Path, name: str = "instance", guid=None) -> None:
        from fmpy import read_model_description  # deferred: fmpy is needed for FMUs only
        from fmpy.fmi2 import FMU2Slave
        from fmpy.fmi3 import FMU3Slave

        md = read_model_description(str(fmu))
        self.fmi3 = md.fmiVersion.startswith("3")
        self.vr = {v.name: v.valueReference for v in md.modelVariables}
        self.messages: list[tuple[int, str, str]] = []
        kind = FMU3Slave if self.fmi3 else FMU2Slave
        self.slave = kind(
            guid=guid or md.guid,
            unzipDirectory=str(unzip_dir),
            modelIdentifier=md.coSimulation.modelIdentifier,
            instanceName=name,
        )

    def instantiate(self) -> FmuInstance:
        if self.fmi3:
            self.slave.instantiate(logMessage=self._log3)
        else:
            self._callbacks = self._fmi2_callbacks()
            self.slave.instantiate(callbacks=self._callbacks)
        self.initialize()
        return self

    def _log3(self, env, status, category, message) -> None:
        self.messages.append((status, category.decode(), message.decode()))

    def _log2(self, env, name, status, category, message) -> None:
        self.messages.append((status, category.decode(), message.decode()))

    def _fmi2_callbacks(self) -> Any:  # fmpy.fmi2.fmi2CallbackFunctions
        # deferred: fmpy is needed for FMUs only
        from fmpy import calloc, free
        from fmpy.fmi2 import (
            fmi2CallbackAllocateMemoryTYPE,
            fmi2CallbackFreeMemoryTYPE,
            fmi2CallbackFunctions,
            fmi2CallbackLoggerTYPE,
        )
        from fmpy.logging import addLoggerProxy  # formats the logger's printf-style message

        callbacks = fmi2CallbackFunctions()
        callbacks.logger = fmi2CallbackLoggerTYPE(self._log2)
        callbacks.allocateMemory = fmi2CallbackAllocateMemoryTYPE(calloc)
        callbacks.freeMemory = fmi2CallbackFreeMemoryTYPE(free)
        addLoggerProxy(ctypes.byref(callbacks))
        return callbacks

    def initialize(self, start_s: float = 0.0) -> None:
        if self.fmi3:
            self.slave.enterInitializationMode(startTime=start_s)
        else:
            self.slave.setupExperiment(startTime=start_s)
            self.slave.enterInitializationMode()
        self.slave.exitInitializationMode()

    def reset(self) -> None:
        self.slave.reset()
        self.initialize()

    def set_inputs(self, gap_m: float, speed_mps: float, front_mps: float, valid: bool) -> None:
        vrs = [self.vr["gap_m"], self.vr["speed_mps"], self.vr["front_speed_mps"]]
        values = [float(gap_m), float(speed_mps), float(front_mps)]
        if self.fmi3:
            self.slave.setFloat64(vrs, values)
        else:
            self.slave.setReal(vrs, values)
        self.slave.setBoolean([self.vr["valid"]], [bool(valid)])

    def do_step(self, time_s: float, step_s: float) -> int:
        """The doStep's FMI status (0: OK, 3: error)."""
        # deferred: fmpy is needed for FMUs only
        from fmpy.fmi1 import FMICallException

        try:
            self.slave.doStep(currentCommunicationPoint=time_s, communicationStepSize=step_s)
        except FMICallException as error:
            return error.status
        return 0

    def outputs(self) -> tuple[float, float, int]:
        vrs = [self.vr["motor_force_N"], self.vr["brake_force_N"]]
        if self.fmi3:
            motor, brake = self.slave.getFloat64(vrs)
            (status,) = self.slave.getUInt32([self.vr["status"]])
        else:
            motor, brake = self.slave.getReal(vrs)
            (status,) = self.slave.getInteger([self.vr["status"]])
        return motor, brake, int(status)

    def step(self, inputs: tuple[float, float, float, bool], time_s: float, step_s: float):
        self.set_inputs(*inputs)
        return self.do_step(time_s, step_s), self.outputs()

    def free(self) -> None:
        self.slave.freeInstance()


class FmuPolicy:
    """An FMU as a simulator policy: set the inputs, doStep, read the command."""

    def __init__(self, name: str, instance: FmuInstance, step_s: float) -> None:
        self.statuses: list[int] = []
        self.name, self.instance, self.step_s = name, instance, step_s

    def reset(self) -> None:
        self.instance.reset()

    def act(self, obs) -> MotorBrake:
        inputs = (obs.gap_m, obs.speed_mps, obs.front_speed_mps, True)
        status, (motor, brake, _) = self.instance.step(inputs, obs.time_s, self.step_s)
        self.statuses.append(status)
        return MotorBrake(motor, brake)


class CPolicy:
    """The software loop: the exported C step function through ctypes."""

    def __init__(self, name: str, step_function) -> None:
        self.name, self.step_function = name, step_function

    def reset(self) -> None:
        self.step_function.reset()

    def act(self, obs) -> MotorBrake:
        motor, brake, _ = self.step_function.step(obs.gap_m, obs.speed_mps, obs.front_speed_mps, 1)
        return MotorBrake(motor, brake)


def fmu_closed_loop(
    fmu: Path, generated: Path, policy: str, cycle: str, models: Models, config: Config
) -> dict[str, Any]:
    """The FMU (through FMPy) and the exported C (ctypes) as the controller of the same plant
    on ``cycle``: how many steps gave identical commands, and the km/kWh of both."""
    import fmpy  # deferred: fmpy is needed for FMUs only

    step_s = config.simulation.time_step_s
    software = CPolicy(policy, ExportedC(generated).step_function(policy))
    want = simulate(software, load_cycle(cycle), models, config)
    with tempfile.TemporaryDirectory(prefix="ecoacc-fmu-check-") as tmp:
        fmpy.extract(str(fmu), tmp)
        instance = FmuInstance(fmu, Path(tmp), policy).instantiate()
        try:
            driver = FmuPolicy(policy, instance, step_s)
            got = simulate(driver, load_cycle(cycle), models, config)
        finally:
            instance.free()
    same = {k: bits(got.trajectory[k]) == bits(want.trajectory[k]) for k in COMPARED}
    identical = same["motor_force_N"] & same["brake_force_N"]  # per step: the commands
    return {
        "fmu": fmu.name,
        "cycle": cycle,
        "steps": int(identical.size),
        "identical_steps": int(np.sum(identical)),
        "identical_trajectory": bool(all(np.all(v) for v in same.values())),
        "fmu_km_per_kWh": got.metrics["km_per_kWh"],
        "c_km_per_kWh": want.metrics["km_per_kWh"],
        "km_per_kWh_difference": got.metrics["km_per_kWh"] - want.metrics["km_per_kWh"],
        "failed_steps": sum(s != 0 for s in driver.statuses),
        "errors_logged": sum(m[0] >= 3 for m in instance.messages),
    }


def bits(values) -> np.ndarray:
    """float64 values as their bit patterns (compare with ==: NaN and -0.0 too)."""
    return np.asarray(values, dtype=np.float64).view(np.uint64)
