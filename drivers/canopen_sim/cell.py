"""The simulated CANopen cell: devices on python-can's in-process ``virtual`` bus, with the arm's truth.

The simulator has its own bus object on the host's virtual channel, as separate hardware would; it
never shares the host's ``canopen.Network``. It knows each joint's true angle (from the drive's or
encoder's counts and the same conversion the config gives the host) so the rig firmware can compute
echoes from where the arm really is. Faults are injected on the simulator side only, by name.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import can
import canopen
import numpy as np
from canopen import objectdictionary as od
from canopen.objectdictionary import datatypes as dt

from drivers.canopen_od import controller_od, generic_od
from drivers.canopen_sim.nodes import MoveRecord, SimAxis, SimController, SimDrive, SimEncoder, monotonic_scaled


@dataclass(frozen=True)
class AxisSpec:
    """One simulated joint: node, profile and the counts ↔ angle conversion."""

    node_id: int
    profile: str  # "cia402" or "cia406"
    counts_per_rad: float  # counts per revolution × gear ratio / 2π
    sign: float
    zero_offset_rad: float
    start_rad: float
    vendor_id: int | None = None
    product_code: int | None = None

    def counts(self, q_rad: float) -> float:
        return self.sign * (q_rad - self.zero_offset_rad) * self.counts_per_rad

    def angle(self, counts: float) -> float:
        return self.zero_offset_rad + self.sign * counts / self.counts_per_rad


class SimCell:
    """The drives, encoders and controller of one simulated cell, running until ``close``."""

    def __init__(self, channel: str, axes: list[AxisSpec], heartbeat_ms: int = 0, time_scale: float = 1.0,
                 controller: tuple[int, list[tuple[int, int, str]]] | None = None, fd: bool = False,
                 quick_stop_option: int = 6):
        self.channel = channel
        self.axes = axes
        self.now = monotonic_scaled(time_scale)
        self.time_scale = time_scale
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False, fd=fd)
        self.network = canopen.Network(self.bus)
        self.network.NOTIFIER_SHUTDOWN_TIMEOUT = 2.0
        self.network.NOTIFIER_CYCLE = 0.1  # bounds how long close() waits for the receive thread
        self.network.connect()
        self.nodes: dict[int, SimAxis] = {}
        self._timers: list[threading.Timer] = []
        self._closed = False
        #: set whenever a drive takes a new set-point and starts moving (tests wait on it)
        self.motion_started = threading.Event()
        for spec in axes:
            dictionary = generic_od(spec.profile, spec.node_id)
            if spec.vendor_id is not None:
                dictionary[0x1018][1].default = spec.vendor_id
            if spec.product_code is not None:
                dictionary[0x1018][2].default = spec.product_code
            dictionary[0x1017].default = heartbeat_ms
            if spec.profile == "cia402":  # the drive's own setting; the host never writes it
                dictionary.add_object(_quick_stop_option_code(quick_stop_option))
            cls = SimDrive if spec.profile == "cia402" else SimEncoder
            node = cls(self.network, spec.node_id, dictionary, self.now, spec.counts(spec.start_rad))
            if isinstance(node, SimDrive):
                node.on_move_start = self._on_move_start
            self.nodes[spec.node_id] = node
        self.controller: SimController | None = None
        if controller is not None:
            node_id, objects = controller
            self.controller = SimController(self.network, node_id, controller_od(node_id, objects), self.now)
        for node in self.all_nodes():
            node.power_on()

    def _on_move_start(self, record: MoveRecord) -> None:
        self.motion_started.set()

    def drives(self) -> list[SimDrive]:
        return [n for n in self.nodes.values() if isinstance(n, SimDrive)]

    def all_nodes(self):
        yield from self.nodes.values()
        if self.controller is not None:
            yield self.controller

    # --- truth -------------------------------------------------------------------------------------
    def true_q(self) -> np.ndarray:
        """Every joint's true angle now (rad)."""
        t = self.now()
        return np.array([s.angle(self.nodes[s.node_id].position(t)[0]) for s in self.axes])

    def guide(self, q_rad: np.ndarray, speed_rad_s: float = math.radians(90), accel_rad_s2: float = math.radians(360)):
        """The scripted mover: move every joint to ``q_rad`` by an outside force (hand guiding)."""
        for s, q in zip(self.axes, q_rad, strict=True):
            self.nodes[s.node_id].guide_to(s.counts(q), speed_rad_s * s.counts_per_rad,
                                           accel_rad_s2 * s.counts_per_rad)

    # --- faults ------------------------------------------------------------------------------------
    def inject(self, fault: str, node: int | None = None, code: int = 0x8611, count: int = 10) -> None:
        """Inject a named fault now: heartbeat_stop, tpdo_missing, emcy, bus_error."""
        if self._closed:
            return
        if fault == "bus_error":
            for _ in range(count):  # error frames as a controller reports them (CAN_ERR_FLAG ids)
                self.bus.send(can.Message(arbitration_id=0x20000004, is_error_frame=True, is_extended_id=True,
                                          data=bytes([0, 0x10, 0, 0, 0, 0, 0, 0])))
            return
        target = self.nodes.get(node, self.controller)
        if target is None or (node is not None and target.id != node):
            raise KeyError(f"no simulated node {node}")
        if fault == "heartbeat_stop":
            target.stop_heartbeat()
        elif fault == "tpdo_missing":
            target.tpdo_muted = True
        elif fault == "emcy":
            target.inject_fault(code)
        else:
            raise ValueError(f"unknown fault {fault!r}")

    def inject_later(self, delay_s: float, fault: str, **kwargs) -> None:
        timer = threading.Timer(delay_s, self.inject, args=(fault,), kwargs=kwargs)
        timer.daemon = True
        self._timers.append(timer)
        timer.start()

    def close(self) -> None:
        self._closed = True
        for timer in self._timers:
            timer.cancel()
        for node in self.all_nodes():
            node.local.nmt.stop_heartbeat()
        self.network.disconnect()


def _quick_stop_option_code(value: int) -> od.ODVariable:
    var = od.ODVariable("Quick stop option code", 0x605A, 0)
    var.data_type = dt.INTEGER16
    var.access_type = "rw"
    var.default = value
    return var
