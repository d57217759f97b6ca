"""Simulated CiA 402 drives and CiA 406 encoders: a position that moves over time, scaled by the device's
own object dictionary.

A drive's position actual value (0x6064) is in encoder increments (CiA 402 position factor 1); how many
make one turn of the joint is its own 0x608F position encoder resolution × 0x6091 gear ratio, an
encoder's its 0x6001 measuring units per revolution. The joint angle those counts stand for also needs
how the device is mounted (sign, the angle at count 0): the cell's ``simulate:`` data, never the host's.

A drive honours its quick stop option code (0x605A) as CiA 402 describes: 1-4 brake (slow-down or quick
stop ramp) and then fall to SWITCH ON DISABLED; 5-8 brake and stay in QUICK STOP ACTIVE, from where an
"enable operation" controlword (transition 16) enables the drive again, whether it comes by SDO or in a
synchronous RPDO actuated by a later SYNC. Each new set-point is logged (``moves``) with the SYNC that
actuated it and the profile's own start and end in simulated time, each state change in ``history``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

from drivers.canopen_sim.motion import Decelerate, Hold, Profile, Trapezoid
from drivers.canopen_sim.node import SimNode

EMCY_COMMUNICATION = 0x8100  # CiA 301: communication (the connection to the NMT master was aborted)


@dataclass(frozen=True)
class Mounting:
    """How a device sits on its joint: +1 when the joint angle grows with the counts; the angle at count 0."""

    sign: int = 1
    zero_offset_rad: float = 0.0


class SimAxis(SimNode):
    """A node with a position that moves over time: a profile in counts, evaluated when read."""

    def __init__(self, network, node_id, dictionary, now, mounting: Mounting = Mounting(), start_rad: float = 0.0):
        super().__init__(network, node_id, dictionary, now)
        self.mounting = mounting
        self.profile: Profile = Hold(self.counts(start_rad))

    def counts_per_rad(self) -> float:
        """Counts per radian of the joint, from the device's own dictionary."""
        raise NotImplementedError

    def counts(self, q_rad: float) -> float:
        return self.mounting.sign * (q_rad - self.mounting.zero_offset_rad) * self.counts_per_rad()

    def angle(self, t: float | None = None) -> float:
        """The joint's true angle (rad) now or at sim time ``t``."""
        return self.mounting.zero_offset_rad + self.mounting.sign * self.position(t)[0] / self.counts_per_rad()

    def position(self, t: float | None = None) -> tuple[float, float]:
        with self.lock:
            return self.profile.at(self.now() if t is None else t)

    def guide_to(self, counts: float, speed: float, accel: float) -> None:
        """Move by an outside force (another controller, hand guiding): the scripted mover's hook."""
        with self.lock:
            t = self.now()
            p, _ = self.profile.at(t)
            self.profile = Trapezoid(p, counts, speed, accel, accel, t)

    def brake(self, decel: float) -> None:
        with self.lock:
            t = self.now()
            p, v = self.profile.at(t)
            self.profile = Decelerate(p, v, decel, t) if v else Hold(p)


@dataclass(frozen=True)
class MoveRecord:
    """One set-point a drive took: the SYNC that actuated it (None: by SDO) and its profile, sim time."""

    sync: int | None
    start: float
    end: float
    target: float


# CiA 402 states and their statusword bits (bits 0-3, 5, 6)
SWITCH_ON_DISABLED, READY, SWITCHED_ON, OPERATION_ENABLED, QUICK_STOP, FAULT = (
    "SWITCH ON DISABLED", "READY TO SWITCH ON", "SWITCHED ON", "OPERATION ENABLED", "QUICK STOP ACTIVE", "FAULT")
_SW = {SWITCH_ON_DISABLED: 0x0040, READY: 0x0021, SWITCHED_ON: 0x0023, OPERATION_ENABLED: 0x0027,
       QUICK_STOP: 0x0007, FAULT: 0x0008}
SW_VOLTAGE, SW_TARGET_REACHED, SW_SETPOINT_ACK = 0x0010, 0x0400, 0x1000


class SimDrive(SimAxis):
    """A CiA 402 servo drive in profile position mode (0x6060 = 1)."""

    def __init__(self, network, node_id, dictionary, now, mounting: Mounting = Mounting(), start_rad: float = 0.0):
        super().__init__(network, node_id, dictionary, now, mounting, start_rad)
        self._state = SWITCH_ON_DISABLED
        self.history: list[tuple[float, str]] = [(now(), SWITCH_ON_DISABLED)]  # (sim time, state entered)
        self._disable_when_stopped = False  # quick stop option 1-4: SWITCH ON DISABLED once at rest
        self.controlword = 0
        self.mode = 0
        self.error_code = 0
        self.setpoint_ack = False
        self.moves: list[MoveRecord] = []
        self.on_move_start: Callable[[MoveRecord], None] | None = None

    @property
    def state(self) -> str:
        with self.lock:
            if self._state == QUICK_STOP and self._disable_when_stopped and self.profile.done(self.now()):
                self._state = SWITCH_ON_DISABLED  # transition 12: the quick stop has ended
            return self._state

    @state.setter
    def state(self, value: str) -> None:
        with self.lock:
            if value != self._state:
                self.history.append((self.now(), value))
            self._state = value
            self._disable_when_stopped = False

    @property
    def target(self) -> int:
        """The last set-point the drive holds (0x607A target position, counts)."""
        return int(self.value(0x607A))

    def counts_per_rad(self) -> float:
        increments = self.value(0x608F, 1) / self.value(0x608F, 2)  # per motor revolution
        gear = self.value(0x6091, 1) / self.value(0x6091, 2)  # motor revolutions per shaft revolution
        return increments * gear / (2 * math.pi)

    def _decel(self) -> float:
        qs = self.local.sdo[0x6085].raw or self.local.sdo[0x6084].raw
        return float(qs or 1e6)

    def quick_stop_option(self) -> int:
        return int(self.local.sdo[0x605A].raw) if 0x605A in self.local.object_dictionary else 2

    def _quick_stop(self) -> None:
        """Transition 11 (OPERATION ENABLED → QUICK STOP ACTIVE), braking as 0x605A says."""
        option = self.quick_stop_option()
        slow_down = option in (1, 5)
        decel = float(self.local.sdo[0x6084].raw or 1e6) if slow_down else self._decel()
        self.brake(decel)
        self.state = QUICK_STOP
        self._disable_when_stopped = option <= 4

    def read_value(self, index, subindex):
        if index == 0x6064:
            return round(self.position()[0])
        if index == 0x606C:
            return round(self.position()[1])
        if index == 0x6041:
            return self.statusword()
        if index == 0x6061:
            return self.mode
        if index == 0x603F:
            return self.error_code
        return None

    def statusword(self) -> int:
        sw = _SW[self.state] | (SW_VOLTAGE if self.state != SWITCH_ON_DISABLED else 0)
        with self.lock:
            if self.profile.done(self.now()):
                sw |= SW_TARGET_REACHED
        if self.setpoint_ack:
            sw |= SW_SETPOINT_ACK
        return sw

    def write_value(self, index, subindex, value) -> None:
        if index == 0x6060:
            self.mode = int(value)
        elif index == 0x6040:
            self._controlword(int(value))
            self.send_event_tpdos()  # a drive sends its statusword PDOs on change

    def _controlword(self, cw: int) -> None:
        old, self.controlword = self.controlword, cw
        if self.state == FAULT:
            if cw & 0x80 and not old & 0x80:
                self.state, self.error_code = SWITCH_ON_DISABLED, 0
                self.local.emcy.reset()
            return
        if cw & 0x02 == 0:  # disable voltage
            self._leave_enabled()
            self.state = SWITCH_ON_DISABLED
        elif cw & 0x06 == 0x02:  # quick stop
            if self.state == OPERATION_ENABLED:
                self._quick_stop()
            elif self.state != QUICK_STOP:
                self.state = SWITCH_ON_DISABLED
        elif self.state == QUICK_STOP:  # only enable operation (option 5-8) leaves it, besides disable voltage
            if cw & 0x0F == 0x0F and self.quick_stop_option() >= 5:
                self.state = OPERATION_ENABLED  # transition 16
                self._profile_position(cw, old)
        elif cw & 0x0F == 0x06:
            self._leave_enabled()
            self.state = READY
        elif cw & 0x0F == 0x07 and self.state in (READY, SWITCHED_ON, OPERATION_ENABLED):
            self._leave_enabled()
            self.state = SWITCHED_ON
        elif cw & 0x0F == 0x0F and self.state in (SWITCHED_ON, OPERATION_ENABLED):
            self.state = OPERATION_ENABLED
            self._profile_position(cw, old)

    def _leave_enabled(self) -> None:
        if self.state == OPERATION_ENABLED:
            self.brake(self._decel())

    def _profile_position(self, cw: int, old: int) -> None:
        if self.mode != 1:
            return
        if cw & 0x100:  # halt
            self.brake(float(self.local.sdo[0x6084].raw or 1e6))
            return
        if cw & 0x10 and not old & 0x10:  # new set-point, rising edge
            sdo = self.local.sdo
            target = float(sdo[0x607A].raw)
            v, a, d = (float(sdo[i].raw) for i in (0x6081, 0x6083, 0x6084))
            v = min(v, float(sdo[0x607F].raw))  # CiA 402: the profile velocity is limited to the max profile velocity
            if cw & 0x40:  # relative
                target += self.position()[0]
            with self.lock:
                t = self.now()
                p, _ = self.profile.at(t)
                self.profile = Trapezoid(p, target, max(v, 1.0), max(a, 1.0), max(d, 1.0), t)
                record = MoveRecord(self.actuating_sync, t, t + self.profile.duration, target)
                self.moves.append(record)
            self.setpoint_ack = True
            if self.on_move_start is not None:
                self.on_move_start(record)
        elif not cw & 0x10:
            self.setpoint_ack = False

    def on_reset(self) -> None:
        self._leave_enabled()
        self.state, self.controlword, self.setpoint_ack = SWITCH_ON_DISABLED, 0, False

    def on_not_operational(self) -> None:
        """CiA 402 0x6007 abort connection option code: what an enabled drive does when the NMT master takes
        it out of OPERATIONAL (1, the default: fault; 2 disable voltage; 3 quick stop; 0 nothing)."""
        if self.state != OPERATION_ENABLED:
            return
        option = int(self.value(0x6007)) if 0x6007 in self.local.object_dictionary else 1
        if option == 1:
            self.inject_fault(EMCY_COMMUNICATION)
        elif option == 2:
            self._controlword(0x00)
        elif option == 3:
            self._quick_stop()

    def inject_fault(self, code: int, emcy: bool = True) -> None:
        """A drive fault: brake, enter FAULT and send the EMCY (as a following error would); without ``emcy``
        only the statusword says so."""
        self._leave_enabled()
        self.state, self.error_code = FAULT, code
        if emcy:
            self.send_emcy(code, 0x01)
        self.send_event_tpdos()


class SimEncoder(SimAxis):
    """A CiA 406 encoder: 0x6004 position value and 0x6030:1 speed from the axis it sits on."""

    def counts_per_rad(self) -> float:
        return self.value(0x6001) / (2 * math.pi)  # measuring units per revolution

    def read_value(self, index, subindex):
        if index == 0x6004:
            return round(self.position()[0])
        if index == 0x6030 and subindex == 1:
            return round(self.position()[1])
        return None
