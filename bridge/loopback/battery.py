"""The battery of the loopback plant: each vehicle's Li-Po pack discharging, its voltage
sagging under load (Chen and Rincon-Mora 2006's open-circuit curve and a series resistance).

Beside :class:`~microswarm.bridge.loopback.plant.Plant.step`; docs/physics.md has the model.
"""
from __future__ import annotations

import numpy as np

from microswarm.airframe import Airframe


def lipo_open_circuit_voltage(soc: np.ndarray, coeffs) -> np.ndarray:
    """Open-circuit voltage of one Li-Po cell [V] at state of charge ``soc`` (0..1):
    c0 exp(-c1 s) + c2 + c3 s + c4 s^2 + c5 s^3, the fit of Chen and Rincon-Mora 2006
    (airframe ``battery_ocv``)."""
    c0, c1, c2, c3, c4, c5 = coeffs
    s = np.asarray(soc, dtype=float)
    return c0 * np.exp(-c1 * s) + c2 + s * (c3 + s * (c4 + s * c5))


def battery_terminal_voltage(soc, power, airframe: Airframe) -> np.ndarray:
    """Pack voltage [V] delivering electrical ``power`` [W] at state of charge ``soc``:
    V = V_oc - R I with I = P / V, the larger root V = (V_oc + sqrt(V_oc^2 - 4 R P)) / 2;
    beyond the pack's maximum power (V_oc^2 / 4R) it is held at V_oc / 2."""
    voc = airframe.battery_cells * lipo_open_circuit_voltage(soc, airframe.battery_ocv)
    r = airframe.battery_cells * airframe.battery_cell_resistance
    return 0.5 * (voc + np.sqrt(np.maximum(voc * voc - 4.0 * r * np.asarray(power, dtype=float), 0.0)))


def electrical_power(rotor_speed, airframe: Airframe) -> np.ndarray:
    """Electrical power [W] drawn by a vehicle with rotor speeds (..., 4) [rad/s]: the rotors'
    mechanical power sum k_M w^3 (the reaction moment of eq. 1 times w) over the drive
    efficiency, plus the avionics."""
    w = np.asarray(rotor_speed, dtype=float)
    return airframe.k_m * (w * w * w).sum(axis=-1) / airframe.drive_efficiency + airframe.avionics_power



class Pack:
    """The packs of n vehicles: ``soc`` state of charge (0..1), ``voltage`` terminal voltage
    [V] and ``current`` [A], arrays (n,), starting at ``charge`` under the avionics' load."""

    def __init__(self, airframe: Airframe, n: int, charge: float):
        if not 0.0 <= charge <= 1.0:
            raise ValueError("battery_charge must be in [0, 1]")
        self.airframe = airframe
        self.soc = np.full(n, float(charge))
        self.voltage = battery_terminal_voltage(self.soc, airframe.avionics_power, airframe)
        self.current = airframe.avionics_power / self.voltage

    def discharge(self, w: np.ndarray, dt: float) -> None:
        """The packs' state over a step of dt [s]: the power of the rotors' speeds w (n, 4)
        drawn at the terminal voltage of the new state of charge."""
        af = self.airframe
        power = electrical_power(w, af)
        self.current = power / self.voltage
        self.soc -= self.current * (dt / (3600.0 * af.battery_capacity))
        np.maximum(self.soc, 0.0, out=self.soc)
        self.voltage = battery_terminal_voltage(self.soc, power, af)
