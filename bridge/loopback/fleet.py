"""Loopback vehicles: the numpy plant, its sensors and the real C firmware, in lockstep at 600 Hz.

One :class:`LoopbackFleet` holds n vehicles.  Each 600 Hz tick: the IMU model
samples the plant, one C call steps every vehicle's firmware (estimator, failsafe,
attitude controller eq. 6, mixer), the plant integrates the rotor commands.  The
mocap model samples the truth at its own rate.  MAVLink bytes from the bridge are
delivered to a vehicle's parser when the link says they arrive (a tick's deliveries in
one C call); the vehicles' outgoing bytes are collected once per ``tx_period`` (the radio
module listens once per 10 ms frame, paper 6.1; one C call for all) and handed to the link.
"""
from __future__ import annotations

import numpy as np

from microswarm.airframe import Airframe
from microswarm.bridge.loopback.firmware import FirmwareFleet
from microswarm.bridge.loopback.plant import Plant
from microswarm.bridge.loopback.sensors import Imu, MocapModel
from microswarm.onboard import ONBOARD

FW_RATE_HZ = float(ONBOARD.tick_hz)  # the firmware's tick rate (paper 3.3), the plant's integration rate
BATTERY_SAMPLE_EVERY = 60             # ticks between battery readings handed to the firmware (its ADC at 10 Hz)


class LoopbackFleet:
    """n simulated vehicles; ``advance_to(t)`` runs whole 600 Hz ticks up to time t [s]."""

    def __init__(self, airframe: Airframe, sysids, starts, rng: np.random.Generator, *,
                 mocap_rate_hz: float = 100.0, imu_noise=None, mocap_noise=None,
                 disturbance=True, ground_effect: bool = False, tx_period: float = 0.01,
                 ceiling_height: float | None = None, inflow: bool = False, downwash: bool = False,
                 room_volume: float | None = None, battery: bool = False, battery_charge: float = 1.0,
                 rotor_drag: bool = False, wake_trail: bool = False):
        """The plant's effects beyond eq. 1-4 (``ceiling_height`` [m] or None, ``inflow``,
        ``downwash`` with ``room_volume`` [m^3] (None: the plant's reference room), ``battery``
        from ``battery_charge``, ``rotor_drag``, ``wake_trail``) are those of :class:`Plant`, off by default."""
        self.airframe = airframe
        self.sysids = [int(s) for s in sysids]
        self.n = len(self.sysids)
        self.index = {s: i for i, s in enumerate(self.sysids)}
        plant_kw = {} if disturbance is True else {"disturbance": disturbance or None}
        if room_volume is not None:
            plant_kw["room_volume"] = room_volume
        self.plant = Plant(airframe, self.n, rng, ground_effect=ground_effect, ceiling_height=ceiling_height,
                           inflow=inflow, downwash=downwash, battery=battery, battery_charge=battery_charge,
                           rotor_drag=rotor_drag, wake_trail=wake_trail, **plant_kw)
        starts = np.asarray(starts, dtype=float).reshape(self.n, 3)
        self.plant.set_pose(np.ones(self.n, bool), starts, np.broadcast_to(np.eye(3), (self.n, 3, 3)))
        self.imu = Imu(airframe, self.n, rng, **({} if imu_noise is None else {"noise": imu_noise}))
        self.mocap = MocapModel(self.n, rng, **({} if mocap_noise is None else {"noise": mocap_noise}))
        self.firmware = FirmwareFleet(self.sysids)
        self.dt = 1.0 / FW_RATE_HZ
        self.ticks = 0
        self._rotor_cmd = np.zeros((self.n, 4))   # the firmware's output each tick, written in place
        self.mocap_every = max(1, round(FW_RATE_HZ / mocap_rate_hz))
        self.tx_every = max(1, round(tx_period * FW_RATE_HZ))
        self.medium = None                   # the RadioMedium the vehicles listen to
        self.channel_of: dict[int, int] = {}  # vehicle index -> its radio channel

    @property
    def time(self) -> float:
        return self.ticks * self.dt

    def attach(self, medium, channels: dict[int, int]) -> None:
        """Put the vehicles on the air: ``channels`` maps system id -> radio channel."""
        self.medium = medium
        self.channel_of = {self.index[s]: c for s, c in channels.items()}
        self._vehicle_on = {c: i for i, c in self.channel_of.items()}

    def advance_to(self, t: float) -> None:
        """Run 600 Hz ticks until the fleet's time reaches t [s] (whole ticks only)."""
        target = int(round(t * FW_RATE_HZ + 1e-9))
        while self.ticks < target:
            now = self.time
            if self.medium is not None:
                due = self.medium.take_for_vehicles(now)
                if due:                     # every delivery of the tick in one C call, in order
                    on = self._vehicle_on
                    self.firmware.rx_many([(on[c], d) for c, d in due if c in on])
            gyro, accel = self.imu.sample(self.plant)
            if self.plant.battery and self.ticks % BATTERY_SAMPLE_EVERY == 0:
                self.firmware.set_battery(self.plant.battery_voltage, self.plant.battery_current)
            self.plant.step(self.firmware.step(gyro, accel, out=self._rotor_cmd), self.dt)
            self.ticks += 1
            if self.ticks % self.mocap_every == 0:
                self.mocap.capture(self.time, self.plant)
            if self.ticks % self.tx_every == 0 and self.medium is not None:
                now = self.time
                sent = self.firmware.tx_all()   # every vehicle's bytes in one C call
                items = [(channel, sent[i]) for i, channel in self.channel_of.items() if sent[i]]
                self.medium.from_vehicles(items, now)
