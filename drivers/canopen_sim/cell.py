"""The simulated CANopen cell: devices on python-can's in-process ``virtual`` bus, with the arm's truth.

The simulator has its own bus object on the host's virtual channel, as separate hardware would; it
never shares the host's ``canopen.Network``. Everything it knows comes from the config's
``robot.simulate`` section (``drivers.canopen_sim.settings``): each device's object dictionary holds its
power-on values (CiA 301 defaults unless that section says otherwise) and its scaling, from which the
cell reports each joint's true angle so the rig firmware can compute echoes from where the arm really
is. Faults are injected on the simulator side only, by name.
"""

from __future__ import annotations

import math
import threading
from pathlib import Path

import can
import canopen
import numpy as np
from canopen import objectdictionary as od

from drivers.canopen_od import controller_od, generic_od
from drivers.canopen_sim.controller import SimController
from drivers.canopen_sim.drive import Mounting, MoveRecord, SimAxis, SimDrive, SimEncoder
from drivers.canopen_sim.motion import monotonic_scaled
from drivers.canopen_sim.settings import SimDrive as SimDriveSettings
from drivers.canopen_sim.settings import SimulateSettings


def drive_dictionary(spec: SimDriveSettings, quick_stop_option: int) -> od.ObjectDictionary:
    """One device's dictionary at its power-on values: the generic one, with this device's own data."""
    d = generic_od(spec.profile, spec.node)
    if spec.vendor_id is not None:
        d[0x1018][1].default = spec.vendor_id
    if spec.product_code is not None:
        d[0x1018][2].default = spec.product_code
    if spec.profile == "cia402":
        d[0x608F][1].default, d[0x608F][2].default = spec.encoder_increments, 1
        d[0x6091][1].default, d[0x6091][2].default = spec.gear
        d[0x605A].default = quick_stop_option  # the drive's own setting; the host never writes it
        if spec.max_profile_velocity is not None:
            d[0x607F].default = spec.max_profile_velocity
    else:
        d[0x6001].default = spec.encoder_increments
    d[0x1006].default = spec.cycle_period_us
    if spec.sync_counter_object == "absent":
        del d[0x1019]
    else:
        d[0x1019].default = spec.sync_counter_overflow
        d[0x1019].access_type = spec.sync_counter_object
    return d


class SimCell:
    """The drives, encoders and controller of one simulated cell, running until ``close``."""

    def __init__(self, channel: str, settings: SimulateSettings, fd: bool = False):
        self.channel = channel
        self.settings = settings
        self.now = monotonic_scaled(settings.time_scale)
        self.time_scale = settings.time_scale
        self.bus = can.Bus(interface="virtual", channel=channel, receive_own_messages=False, fd=fd)
        self.network = canopen.Network(self.bus)
        self.network.NOTIFIER_SHUTDOWN_TIMEOUT = 2.0
        self.network.NOTIFIER_CYCLE = 0.1  # bounds how long close() waits for the receive thread
        self.network.connect()
        self.nodes: dict[int, SimAxis] = {}  # in the arm's joint order
        self._timers: list[threading.Timer] = []
        self._closed = False
        #: set whenever a drive takes a new set-point and starts moving (tests wait on it)
        self.motion_started = threading.Event()
        for spec in settings.drives:
            cls = SimDrive if spec.profile == "cia402" else SimEncoder
            node = cls(self.network, spec.node, drive_dictionary(spec, settings.quick_stop_option), self.now,
                       Mounting(spec.sign, math.radians(spec.zero_offset_deg)), math.radians(spec.start_deg))
            if isinstance(node, SimDrive):
                node.on_move_start = self._on_move_start
            self.nodes[spec.node] = node
        self.controller: SimController | None = None
        c = settings.controller
        if c is not None:
            dictionary = controller_od(c.node, [(o.index, o.subindex, o.type) for o in c.objects])
            state = Path(c.state_file) if c.state_file else None
            self.controller = SimController(self.network, c.node, dictionary, self.now, state)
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
        """Every joint's true angle now (rad), in the arm's joint order."""
        t = self.now()
        return np.array([n.angle(t) for n in self.nodes.values()])

    def guide(self, q_rad: np.ndarray, speed_rad_s: float = math.radians(90), accel_rad_s2: float = math.radians(360)):
        """The scripted mover: move every joint to ``q_rad`` by an outside force (hand guiding)."""
        for node, q in zip(self.nodes.values(), q_rad, strict=True):
            cpr = node.counts_per_rad()
            node.guide_to(node.counts(q), speed_rad_s * cpr, accel_rad_s2 * cpr)

    # --- faults ------------------------------------------------------------------------------------
    def inject(self, fault: str, node: int | None = None, code: int = 0x8611, count: int = 10) -> None:
        """Inject a named fault now: heartbeat_stop, tpdo_missing, sdo_mute, emcy, drive_fault_quiet, bus_error."""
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
        elif fault == "sdo_mute":
            target.mute_sdo()
        elif fault == "emcy":
            target.inject_fault(code)
        elif fault == "drive_fault_quiet":
            target.inject_fault(code, emcy=False)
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
