"""Simulated CANopen devices on canopen's LocalNode: CiA 402 drives, CiA 406 encoders, a TCP controller.

LocalNode (canopen 2.4.1) gives the SDO server, the NMT slave state and heartbeat, and EMCY sending.
It does not send TPDOs on SYNC, tie PDO data to its dictionary, follow a remapping done over SDO, keep
received RPDOs, or send a boot-up after an NMT reset; ``SimNode`` does those itself, reading the PDO
communication and mapping records from the node's own data store, as a real device would.
All callbacks run on the simulator network's receive thread; motion state is guarded by a lock because
the rig firmware and the scripted mover read positions from other threads.

A drive honours its quick stop option code (0x605A) as CiA 402 describes: 1-4 brake (slow-down or quick
stop ramp) and then fall to SWITCH ON DISABLED; 5-8 brake and stay in QUICK STOP ACTIVE, from where an
"enable operation" controlword (transition 16) enables the drive again, whether it comes by SDO or in a
synchronous RPDO actuated by a later SYNC. Each new set-point is logged (``moves``) with the SYNC that
actuated it and the profile's own start and end in simulated time.
"""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import canopen
from canopen import objectdictionary as od
from canopen.node import LocalNode

from drivers.canopen_sim.motion import Decelerate, Hold, Profile, Trapezoid

NMT_RESET_NODE, NMT_RESET_COMM, NMT_START = 0x81, 0x82, 0x01
OPERATIONAL, PRE_OPERATIONAL = "OPERATIONAL", "PRE-OPERATIONAL"
SYNC_COB = 0x80


def _u32(data: bytes) -> int:
    return struct.unpack_from("<I", data)[0]


class SimNode:
    """A LocalNode plus the PDO, boot-up and fault-injection behaviour LocalNode lacks."""

    def __init__(self, network: canopen.Network, node_id: int, dictionary: od.ObjectDictionary,
                 now: Callable[[], float]):
        self.id = node_id
        self.now = now
        self.local = LocalNode(node_id, dictionary)
        network.add_node(self.local)
        self.network = network
        self.lock = threading.RLock()
        self._rpdo_subscribed: dict[int, int] = {}  # cob id → PDO number (0-based)
        self._rpdo_pending: dict[int, bytes] = {}  # PDO number → data awaiting the next SYNC
        self._sync_count = 0
        self.actuating_sync: int | None = None  # the SYNC (its counter) whose RPDOs are being actuated now
        # fault injection
        self.heartbeat_stopped = False
        self.tpdo_muted = False
        self.local.add_read_callback(self._on_read)
        self.local.add_write_callback(self._on_write)
        network.subscribe(0, self._on_nmt)
        network.subscribe(SYNC_COB, self._on_sync)

    # --- lifecycle -------------------------------------------------------------------------------------
    def power_on(self) -> None:
        """Boot: INITIALISING → boot-up message → PRE-OPERATIONAL, heartbeat per 0x1017."""
        self._boot()

    def _boot(self) -> None:
        nmt = self.local.nmt
        nmt.stop_heartbeat()
        self.local.data_store = {k: v for k, v in self.local.data_store.items() if not 0x1000 <= k < 0x2000}
        self._unsubscribe_rpdos()
        # canopen's public NMT state setter does the boot: entering INITIALISING sends the boot-up message,
        # and INITIALISING → PRE-OPERATIONAL starts the heartbeat at 0x1017 (now the default again)
        nmt.state = "INITIALISING"
        nmt.state = "PRE-OPERATIONAL"
        if self.heartbeat_stopped:
            nmt.stop_heartbeat()

    def _on_nmt(self, can_id: int, data: bytes, timestamp: float) -> None:
        cmd, target = data[0], data[1]
        if target not in (0, self.id):
            return
        if cmd in (NMT_RESET_NODE, NMT_RESET_COMM):
            self._boot()
            self.on_reset()
        elif cmd == NMT_START:
            self._subscribe_rpdos()
        if self.local.nmt.state != OPERATIONAL:
            self.on_not_operational()

    def stop_heartbeat(self) -> None:
        """Fault injection: the node falls silent on heartbeat (as if it lost power or hung)."""
        self.heartbeat_stopped = True
        self.local.nmt.stop_heartbeat()

    def on_reset(self) -> None:
        """Application reset hook."""

    def on_not_operational(self) -> None:
        """A drive leaving OPERATIONAL reacts like a fault: stop."""

    # --- object dictionary ----------------------------------------------------------------------------
    def _on_read(self, index: int, subindex: int, od):
        return self.read_value(index, subindex)

    def read_value(self, index: int, subindex: int):
        """Live value of an object, or None to use the stored one."""
        return None

    def _on_write(self, index: int, subindex: int, od, data: bytes) -> None:
        value = od.decode_raw(data)
        self.write_value(index, subindex, value)

    def write_value(self, index: int, subindex: int, value) -> None:
        """Application reaction to a write (SDO or RPDO)."""

    # --- PDOs ---------------------------------------------------------------------------------------
    def _pdo_config(self, com: int, mapping: int) -> tuple[int, int, list[tuple[int, int, int]]] | None:
        if com not in self.local.object_dictionary:
            return None
        cob = _u32(self.local.get_data(com, 1))
        if cob & 0x8000_0000:
            return None
        trans = self.local.get_data(com, 2)[0]
        n = self.local.get_data(mapping, 0)[0]
        entries = []
        for s in range(1, n + 1):
            e = _u32(self.local.get_data(mapping, s))
            entries.append((e >> 16, (e >> 8) & 0xFF, e & 0xFF))
        return cob & 0x7FF, trans, entries

    def _subscribe_rpdos(self) -> None:
        self._unsubscribe_rpdos()
        for n in range(4):
            cfg = self._pdo_config(0x1400 + n, 0x1600 + n)
            if cfg is not None:
                self._rpdo_subscribed[cfg[0]] = n
                self.network.subscribe(cfg[0], self._on_rpdo)

    def _unsubscribe_rpdos(self) -> None:
        for cob in self._rpdo_subscribed:
            self.network.unsubscribe(cob, self._on_rpdo)
        self._rpdo_subscribed.clear()
        self._rpdo_pending.clear()

    def _on_rpdo(self, can_id: int, data: bytes, timestamp: float) -> None:
        n = self._rpdo_subscribed.get(can_id)
        if n is None or self.local.nmt.state != OPERATIONAL:
            return
        cfg = self._pdo_config(0x1400 + n, 0x1600 + n)
        if cfg is None:
            return
        if cfg[1] <= 240:
            self._rpdo_pending[n] = bytes(data)  # synchronous: actuate on the next SYNC
        else:
            self._apply_rpdo(n, bytes(data))

    def _apply_rpdo(self, n: int, data: bytes) -> None:
        cfg = self._pdo_config(0x1400 + n, 0x1600 + n)
        if cfg is None:
            return
        offset, deferred = 0, []
        for index, sub, bits in cfg[2]:
            size = bits // 8
            if index == 0x6040:  # the controlword acts on the PDO's other set-points: take them first
                deferred.append((index, sub, data[offset:offset + size]))
            else:
                self.local.set_data(index, sub, data[offset:offset + size])
            offset += size
        for index, sub, chunk in deferred:
            self.local.set_data(index, sub, chunk)

    def _on_sync(self, can_id: int, data: bytes, timestamp: float) -> None:
        if self.local.nmt.state != OPERATIONAL:
            return
        self._sync_count += 1
        frames = []
        with self.lock:  # latch every TPDO at one instant, then actuate the RPDOs of this SYNC
            for n in range(4):
                cfg = self._pdo_config(0x1800 + n, 0x1A00 + n)
                if cfg is None or not 1 <= cfg[1] <= 240 or self._sync_count % cfg[1]:
                    continue
                payload = b"".join(self.local.get_data(i, s)[: b // 8] for i, s, b in cfg[2])
                frames.append((cfg[0], payload))
            pending, self._rpdo_pending = self._rpdo_pending, {}
            self.actuating_sync = data[0] if data else self._sync_count
            try:
                for n, payload in sorted(pending.items()):
                    self._apply_rpdo(n, payload)
            finally:
                self.actuating_sync = None
        if self.tpdo_muted:
            return
        for cob, payload in frames:
            self.network.send_message(cob, payload)

    def send_emcy(self, code: int, register: int = 0x01, data: bytes = b"") -> None:
        self.local.emcy.send(code, register, data)


class SimAxis(SimNode):
    """A node with a position that moves over time: a profile in counts, evaluated when read."""

    def __init__(self, network, node_id, dictionary, now, start_counts: float = 0.0):
        super().__init__(network, node_id, dictionary, now)
        self.profile: Profile = Hold(float(start_counts))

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

    def __init__(self, network, node_id, dictionary, now, start_counts: float = 0.0):
        super().__init__(network, node_id, dictionary, now, start_counts)
        self._state = SWITCH_ON_DISABLED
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
            self._state = value
            self._disable_when_stopped = False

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
        if self.state == OPERATION_ENABLED:
            self.brake(self._decel())
            self.state = QUICK_STOP

    def inject_fault(self, code: int) -> None:
        """A drive fault: brake, enter FAULT and send the EMCY (as a following error would)."""
        self._leave_enabled()
        self.state, self.error_code = FAULT, code
        self.send_emcy(code, 0x01)


class SimEncoder(SimAxis):
    """A CiA 406 encoder: 0x6004 position value and 0x6030:1 speed from the axis it sits on."""

    def read_value(self, index, subindex):
        if index == 0x6004:
            return round(self.position()[0])
        if index == 0x6030 and subindex == 1:
            return round(self.position()[1])
        return None

    def inject_fault(self, code: int) -> None:
        self.send_emcy(code, 0x01)


class SimController(SimNode):
    """A robot controller that keeps the TCP write-back objects (plain stored values)."""


def monotonic_scaled(scale: float) -> Callable[[], float]:
    """Simulated device time: ``scale`` times faster than the wall, so tests move quickly."""
    t0 = time.monotonic()
    return lambda: (time.monotonic() - t0) * scale
