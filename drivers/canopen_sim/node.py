"""A strict simulated CANopen node on canopen's LocalNode: NMT, SYNC consumer, PDOs and their CiA 301 rules.

LocalNode (canopen 2.4) gives the SDO server, the NMT slave state and heartbeat, and EMCY sending. It does
not send TPDOs on SYNC, tie PDO data to its dictionary, follow a remapping done over SDO, keep received
RPDOs, check a SYNC's length, refuse what CiA 301 forbids, or send a boot-up after an NMT reset;
``SimNode`` does those itself, reading the PDO records from the node's own data store as a real device
would. The rules it enforces are the strict ones (CANopenNode's):

- a SYNC whose length does not match the node's own 0x1019 (0: no data; 2..240: one counter byte) is
  ignored (no TPDO, no RPDO actuated) and signalled with EMCY 0x8240, once per error state (until an NMT
  reset); a node without 0x1019 takes any SYNC;
- 0x1019 only takes 0 or 2..240 (abort 0609 0030h) and only while 0x1006 is 0 (abort 0800 0022h);
- a PDO's COB-ID may not change its CAN-ID while the PDO is valid, has bits 11-29 clear, and may not be
  made valid with an empty mapping or a restricted CAN-ID (0609 0030h); its mapping may only be written
  while the PDO is invalid and, for sub-indices ≥ 1, while sub-index 0 is 0 (0601 0000h), with objects
  that exist and are mappable (0602 0000h / 0604 0041h) and fit in 8 bytes (0604 0042h);
- an RPDO shorter than its mapping is ignored with EMCY 0x8210, a longer one used with EMCY 0x8220;
- event-driven TPDOs (types 254, 255) are sent when their data changes on a device event (subclasses
  call ``send_event_tpdos``).

Non-volatile memory (``stored``) gives the power-on values over the dictionary's defaults: NMT reset node
reloads every object from it, reset communication only 0x1000-0x1FFF.
All callbacks run on the simulator network's receive thread; motion state is guarded by a lock because
the rig firmware and the scripted mover read positions from other threads.
"""

from __future__ import annotations

import copy
import struct
import threading
from collections import deque
from collections.abc import Callable

import canopen
from canopen import objectdictionary as od
from canopen.node import LocalNode
from canopen.sdo import SdoAbortedError

from drivers.canopen_od import PDO_NOT_VALID, RPDO_COM, RPDO_MAP, TPDO_COM, TPDO_MAP

NMT_RESET_NODE, NMT_RESET_COMM, NMT_START = 0x81, 0x82, 0x01
OPERATIONAL, PRE_OPERATIONAL = "OPERATIONAL", "PRE-OPERATIONAL"
SYNC_COB = 0x80
SYNC_COUNTER, CYCLE_PERIOD = 0x1019, 0x1006
EMCY_SYNC_LENGTH, EMCY_PDO_SHORT, EMCY_PDO_LONG = 0x8240, 0x8210, 0x8220
ERR_REG_GENERIC, ERR_REG_COMMUNICATION = 0x01, 0x10
# SDO abort codes (CiA 301)
UNSUPPORTED_ACCESS, NOT_IN_OD, NOT_MAPPABLE, MAP_TOO_LONG = 0x0601_0000, 0x0602_0000, 0x0604_0041, 0x0604_0042
NO_SUBINDEX, INVALID_VALUE, DEVICE_STATE = 0x0609_0011, 0x0609_0030, 0x0800_0022
#: CAN-IDs CiA 301 reserves (NMT, SYNC/EMCY, TIME/EMCY, SDO, NMT error control, LSS and others)
_RESTRICTED = [(0x000, 0x07F), (0x101, 0x180), (0x581, 0x5FF), (0x601, 0x67F), (0x6E0, 0x6FF), (0x701, 0x7FF)]
PDO_COUNT = 4


def _u32(data: bytes) -> int:
    return struct.unpack_from("<I", data)[0]


def restricted(can_id: int) -> bool:
    return any(lo <= can_id <= hi for lo, hi in _RESTRICTED)


class SimNode:
    """A LocalNode plus the PDO, SYNC, boot-up, CiA 301 write rules and fault injection LocalNode lacks."""

    def __init__(self, network: canopen.Network, node_id: int, dictionary: od.ObjectDictionary,
                 now: Callable[[], float]):
        self.id = node_id
        self.now = now
        self.local = LocalNode(node_id, dictionary)
        network.add_node(self.local)
        self.network = network
        self.lock = threading.RLock()
        self.stored: dict[int, dict[int, bytes]] = {}  # non-volatile memory: power-on values
        self._rpdo_subscribed: dict[int, int] = {}  # cob id → PDO number (0-based)
        self._rpdo_pending: dict[int, bytes] = {}  # PDO number → data awaiting the next SYNC
        self._event_sent: dict[int, bytes] = {}  # TPDO number → the data its last event sent
        self._sync_count = 0
        self.actuating_sync: int | None = None  # the SYNC (its counter) whose RPDOs are being actuated now
        #: the counter byte of every SYNC taken since the last reset (None: a SYNC without one)
        self.sync_counters: deque[int | None] = deque(maxlen=4096)
        self.errors: set[int] = set()  # EMCY codes signalled and not cleared (one EMCY per error state)
        self.emcy_log: list[int] = []  # every EMCY error code this node sent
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
        self._boot(NMT_RESET_NODE)

    def _boot(self, reset: int) -> None:
        nmt = self.local.nmt
        nmt.stop_heartbeat()
        stored = copy.deepcopy(self.stored)
        if reset == NMT_RESET_NODE:
            self.local.data_store = stored
        else:  # reset communication: the communication area only
            keep = {k: v for k, v in self.local.data_store.items() if not 0x1000 <= k < 0x2000}
            self.local.data_store = {**keep, **{k: v for k, v in stored.items() if 0x1000 <= k < 0x2000}}
        self._unsubscribe_rpdos()
        self._event_sent.clear()
        self._sync_count = 0
        self.sync_counters.clear()
        self.errors.clear()
        # canopen's public NMT state setter does the boot: entering INITIALISING sends the boot-up message,
        # and INITIALISING → PRE-OPERATIONAL starts the heartbeat at 0x1017
        nmt.state = "INITIALISING"
        nmt.state = PRE_OPERATIONAL
        if self.heartbeat_stopped:
            nmt.stop_heartbeat()

    def _on_nmt(self, can_id: int, data: bytes, timestamp: float) -> None:
        cmd, target = data[0], data[1]
        if target not in (0, self.id):
            return
        if cmd in (NMT_RESET_NODE, NMT_RESET_COMM):
            self._boot(cmd)
            self.on_reset()
        elif cmd == NMT_START:
            self._subscribe_rpdos()
            self.send_event_tpdos()
        if self.local.nmt.state != OPERATIONAL:
            self.on_not_operational()

    def stop_heartbeat(self) -> None:
        """Fault injection: the node falls silent on heartbeat (as if it lost power or hung)."""
        self.heartbeat_stopped = True
        self.local.nmt.stop_heartbeat()

    def mute_sdo(self) -> None:
        """Fault injection: the SDO server stops answering (a hung application); SDO clients time out."""
        self.network.unsubscribe(self.local.sdo.rx_cobid, self.local.sdo.on_request)

    def on_reset(self) -> None:
        """Application reset hook."""

    def on_not_operational(self) -> None:
        """A drive leaving OPERATIONAL reacts like a fault: stop."""

    # --- object dictionary ----------------------------------------------------------------------------
    def value(self, index: int, subindex: int = 0):
        """An object's current value, decoded (KeyError if the node does not have it)."""
        obj = self.local.object_dictionary[index]
        if not isinstance(obj, od.ODVariable):
            obj = obj[subindex]
        return obj.decode_raw(self.local.get_data(index, subindex))

    def _on_read(self, index: int, subindex: int, od):
        return self.read_value(index, subindex)

    def read_value(self, index: int, subindex: int):
        """Live value of an object, or None to use the stored one."""
        return None

    def _on_write(self, index: int, subindex: int, od, data: bytes) -> None:
        value = od.decode_raw(data)
        self.check_write(index, subindex, value)  # raises SdoAbortedError: nothing is stored
        self.write_value(index, subindex, value)

    def check_write(self, index: int, subindex: int, value) -> None:
        """Refuse what CiA 301 forbids, with its abort code."""
        if RPDO_COM <= index < RPDO_COM + PDO_COUNT or TPDO_COM <= index < TPDO_COM + PDO_COUNT:
            self._check_pdo_com(index, subindex, int(value))
        elif RPDO_MAP <= index < RPDO_MAP + PDO_COUNT or TPDO_MAP <= index < TPDO_MAP + PDO_COUNT:
            self._check_pdo_map(index, subindex, int(value))
        elif index == SYNC_COUNTER:
            if value == 1 or value > 240:
                raise SdoAbortedError(INVALID_VALUE)
            if CYCLE_PERIOD in self.local.object_dictionary and self.value(CYCLE_PERIOD):
                raise SdoAbortedError(DEVICE_STATE)

    def write_value(self, index: int, subindex: int, value) -> None:
        """Application reaction to a write (SDO or RPDO)."""

    # --- PDO rules --------------------------------------------------------------------------------------
    def _pdo_valid(self, com: int) -> bool:
        return not self.value(com, 1) & PDO_NOT_VALID

    def _mapped(self, mapping: int, count: int) -> list[tuple[int, int, int]]:
        entries = []
        for s in range(1, count + 1):
            e = self.value(mapping, s)
            entries.append((e >> 16, (e >> 8) & 0xFF, e & 0xFF))
        return entries

    def _check_pdo_com(self, com: int, sub: int, value: int) -> None:
        rx = com < TPDO_COM
        if sub == 1:
            valid, can_id = not value & PDO_NOT_VALID, value & 0x7FF
            if value & 0x3FFF_F800:  # bits 11-29: no 29-bit CAN-IDs here
                raise SdoAbortedError(INVALID_VALUE)
            if valid and self._pdo_valid(com) and can_id != self.value(com, 1) & 0x7FF:
                raise SdoAbortedError(INVALID_VALUE)  # disable the PDO before giving it another CAN-ID
            if valid and (restricted(can_id) or self.value(com + 0x200, 0) == 0):
                raise SdoAbortedError(INVALID_VALUE)
        elif sub == 2:
            if 241 <= value <= 253:  # reserved, or RTR-only (which this node does not do)
                raise SdoAbortedError(INVALID_VALUE)
        elif sub == 3 and not rx and self._pdo_valid(com):  # inhibit time: only while the PDO is invalid
            raise SdoAbortedError(INVALID_VALUE)

    def _check_pdo_map(self, mapping: int, sub: int, value: int) -> None:
        rx = mapping < TPDO_MAP
        if self._pdo_valid(mapping - 0x200) or (sub > 0 and self.value(mapping, 0) != 0):
            raise SdoAbortedError(UNSUPPORTED_ACCESS)  # CiA 301: disable the PDO, then clear sub-index 0
        if sub == 0:
            if value > 8:
                raise SdoAbortedError(MAP_TOO_LONG)
            bits = sum(self._entry_bits(e, rx) for e in self._mapped(mapping, value))
            if bits > 64:
                raise SdoAbortedError(MAP_TOO_LONG)
        else:
            self._entry_bits(((value >> 16), (value >> 8) & 0xFF, value & 0xFF), rx)

    def _entry_bits(self, entry: tuple[int, int, int], rx: bool) -> int:
        """The length of one mapping entry, or the abort a real node gives for it."""
        index, sub, bits = entry
        if bits % 8:
            raise SdoAbortedError(NOT_MAPPABLE)
        if index < 0x20 and sub == 0:  # dummy entry
            return bits
        dictionary = self.local.object_dictionary
        if index not in dictionary:
            raise SdoAbortedError(NOT_IN_OD)
        obj = dictionary[index]
        if not isinstance(obj, od.ODVariable):
            if sub not in obj:
                raise SdoAbortedError(NO_SUBINDEX)
            obj = obj[sub]
        if not obj.pdo_mappable or bits > len(obj) or not (obj.writable if rx else obj.readable):
            raise SdoAbortedError(NOT_MAPPABLE)
        return bits

    # --- PDOs ---------------------------------------------------------------------------------------
    def _pdo_config(self, com: int, mapping: int) -> tuple[int, int, list[tuple[int, int, int]]] | None:
        if com not in self.local.object_dictionary or not self._pdo_valid(com):
            return None
        cob = self.value(com, 1)
        return cob & 0x7FF, self.value(com, 2), self._mapped(mapping, self.value(mapping, 0))

    def _payload(self, entries: list[tuple[int, int, int]]) -> bytes:
        return b"".join(self.local.get_data(i, s)[: b // 8] if not (i < 0x20 and s == 0) else bytes(b // 8)
                        for i, s, b in entries)

    def _subscribe_rpdos(self) -> None:
        self._unsubscribe_rpdos()
        for n in range(PDO_COUNT):
            cfg = self._pdo_config(RPDO_COM + n, RPDO_MAP + n)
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
        cfg = self._pdo_config(RPDO_COM + n, RPDO_MAP + n)
        if cfg is None:
            return
        size = sum(b for _, _, b in cfg[2]) // 8
        if len(data) < size:
            self.signal(EMCY_PDO_SHORT, ERR_REG_GENERIC | ERR_REG_COMMUNICATION)
            return
        if len(data) > size:
            self.signal(EMCY_PDO_LONG, ERR_REG_GENERIC | ERR_REG_COMMUNICATION)
        else:
            self.errors -= {EMCY_PDO_SHORT, EMCY_PDO_LONG}
        if cfg[1] <= 240:
            self._rpdo_pending[n] = bytes(data)  # synchronous: actuate on the next SYNC
        else:
            self._apply_rpdo(n, bytes(data))

    def _apply_rpdo(self, n: int, data: bytes) -> None:
        cfg = self._pdo_config(RPDO_COM + n, RPDO_MAP + n)
        if cfg is None:
            return
        offset, deferred = 0, []
        for index, sub, bits in cfg[2]:
            size = bits // 8
            if index < 0x20 and sub == 0:
                pass  # dummy entry: skipped
            elif index == 0x6040:  # the controlword acts on the PDO's other set-points: take them first
                deferred.append((index, sub, data[offset:offset + size]))
            else:
                self.local.set_data(index, sub, data[offset:offset + size])
            offset += size
        for index, sub, chunk in deferred:
            self.local.set_data(index, sub, chunk)

    def _sync_length_ok(self, data: bytes) -> bool:
        if SYNC_COUNTER not in self.local.object_dictionary:
            return True  # a node without the counter object takes any SYNC
        return len(data) == (1 if self.value(SYNC_COUNTER) else 0)

    def _on_sync(self, can_id: int, data: bytes, timestamp: float) -> None:
        state = self.local.nmt.state
        if state not in (OPERATIONAL, PRE_OPERATIONAL):
            return
        if not self._sync_length_ok(data):
            self.signal(EMCY_SYNC_LENGTH, ERR_REG_GENERIC | ERR_REG_COMMUNICATION, bytes([len(data)]))
            return  # ignored: no TPDO latched, no RPDO actuated
        self.sync_counters.append(data[0] if data else None)
        if state != OPERATIONAL:
            return
        self._sync_count += 1
        frames = []
        with self.lock:  # latch every TPDO at one instant, then actuate the RPDOs of this SYNC
            for n in range(PDO_COUNT):
                cfg = self._pdo_config(TPDO_COM + n, TPDO_MAP + n)
                if cfg is None or not 1 <= cfg[1] <= 240 or self._sync_count % cfg[1]:
                    continue
                frames.append((cfg[0], self._payload(cfg[2])))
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

    def send_event_tpdos(self) -> None:
        """Event-driven TPDOs (254, 255): send those whose data changed since they were last sent."""
        if self.local.nmt.state != OPERATIONAL or self.tpdo_muted:
            return
        for n in range(PDO_COUNT):
            cfg = self._pdo_config(TPDO_COM + n, TPDO_MAP + n)
            if cfg is None or cfg[1] < 254:
                continue
            payload = self._payload(cfg[2])
            if self._event_sent.get(n) != payload:
                self._event_sent[n] = payload
                self.network.send_message(cfg[0], payload)

    # --- emergencies ------------------------------------------------------------------------------------
    def inject_fault(self, code: int, emcy: bool = True) -> None:
        """Fault injection: the device reports an error (an EMCY with ``code``)."""
        if emcy:
            self.send_emcy(code, ERR_REG_GENERIC)

    def signal(self, code: int, register: int, data: bytes = b"") -> None:
        """Enter an error state: one EMCY on entering it, none while it lasts."""
        if code in self.errors:
            return
        self.errors.add(code)
        self.send_emcy(code, register, data)

    def send_emcy(self, code: int, register: int = ERR_REG_GENERIC, data: bytes = b"") -> None:
        if self.local.nmt.state == "STOPPED":
            return  # CiA 301: a STOPPED node sends no EMCY
        self.emcy_log.append(code)
        self.local.emcy.send(code, register, data)
