"""The ``robot.simulate`` section: the physical devices of a simulated CANopen cell.

This is the simulator's own truth, never the adapter's ``joints:`` or ``write_back:`` settings: each
drive's encoder and gearbox (written into its object dictionary as 0x608F and 0x6091, or 0x6001 on an
encoder), how it is mounted on the arm, where the arm starts, and the CiA 301 values it powers on with.
A config whose ``joints:`` disagree with these drives is wrong in the way a real cell's would be.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

TCP_OBJECTS = [{"axis": a, "index": 0x2200, "subindex": s + 1, "type": "real32"}
               for s, a in enumerate(("x_mm", "y_mm", "z_mm", "rx_deg", "ry_deg", "rz_deg"))]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class SimDrive(_Section):
    """One physical joint: a CiA 402 drive (or CiA 406 encoder) on the arm, in kinematic order."""

    node: int = Field(ge=1, le=127)
    profile: Literal["cia402", "cia406"] = "cia402"
    encoder_increments: int = Field(default=4096, gt=0)  # per motor revolution: 0x608F:1 (cia406: 0x6001)
    gear: tuple[int, int] = (1, 1)  # 0x6091: motor revolutions, shaft (joint) revolutions
    sign: Literal[1, -1] = 1  # how it is mounted: +1 when the joint angle grows with the counts
    zero_offset_deg: float = 0.0  # the joint angle at count 0 (where the arm was homed)
    start_deg: float = 0.0  # where the arm is at power-on
    vendor_id: int | None = None  # 0x1018:1, the generic dictionary's when omitted
    product_code: int | None = None  # 0x1018:2
    #: 0x1019 synchronous counter overflow value at power-on (CiA 301: 0, SYNC without a counter)
    sync_counter_overflow: int = Field(default=0, ge=0, le=240)
    #: 0x1019 as this drive implements it: rw, ro (a write is refused) or absent (no counter check)
    sync_counter_object: Literal["rw", "ro", "absent"] = "rw"
    cycle_period_us: int = Field(default=0, ge=0)  # 0x1006 at power-on; CiA 301 refuses 0x1019 writes while ≠ 0
    #: 0x607F max profile velocity (counts/s; the generic dictionary's 0xFFFFFFFF when omitted): the drive runs
    #: a set-point no faster than this, whatever 0x6081 asks (a drive limited for commissioning)
    max_profile_velocity: int | None = Field(default=None, ge=1, le=0xFFFFFFFF)

    @field_validator("sync_counter_overflow")
    @classmethod
    def _counter_range(cls, v):
        if v == 1:
            raise ValueError("0 (no counter) or 2..240")
        return v

    @field_validator("gear")
    @classmethod
    def _gear_positive(cls, v):
        if min(v) < 1:
            raise ValueError("motor and shaft revolutions must be ≥ 1")
        return v

    @model_validator(mode="after")
    def _encoder_gear(self):
        if self.profile == "cia406" and self.gear != (1, 1):
            raise ValueError("a cia406 encoder sits on the joint: gear must be [1, 1]")
        return self


class SimTcpObject(_Section):
    axis: str
    index: int = Field(ge=0x2000, le=0x5FFF)
    subindex: int = Field(default=0, ge=0, le=255)
    type: Literal["real32", "real64", "int16", "int32"] = "real32"


class SimController(_Section):
    """The robot controller node that holds the TCP (a CANopen device with CiA 301 0x1010 store)."""

    node: int = Field(ge=1, le=127)
    objects: list[SimTcpObject] = [SimTcpObject(**o) for o in TCP_OBJECTS]
    #: where its non-volatile memory lives (written on 0x1010 "save", loaded at power-on); relative
    #: paths are from the working directory. Omitted: nothing survives the process.
    state_file: str | None = None


class SimFault(_Section):
    """A fault the simulator injects (tests and demos of the fault paths)."""

    #: emcy: a drive fault with its EMCY; drive_fault_quiet: the same fault, its EMCY lost (a drive whose EMCY
    #: producer is disabled, 0x1014 bit 31): only the statusword tells
    fault: Literal["heartbeat_stop", "tpdo_missing", "sdo_mute", "emcy", "drive_fault_quiet", "bus_error"]
    node: int | None = None
    at_move: int = Field(default=1, ge=1)  # during this move (1-based)
    delay_s: float = Field(default=0.0, ge=0)  # after the move starts (wall time)
    code: int = 0x8611  # EMCY error code (following error)


class SimulateSettings(_Section):
    """Run in-process simulated nodes on the virtual bus (``bus.interface`` must be virtual)."""

    drives: list[SimDrive] = Field(min_length=1)
    controller: SimController | None = None
    time_scale: float = Field(default=1.0, gt=0, le=50)  # simulated devices move this much faster than wall time
    mover: bool = True  # motion external: a scripted mover answers the prompt by moving the simulated arm
    mover_error_deg: float = Field(default=0.05, ge=0)  # where the mover leaves each joint, off the target
    #: the simulated drives' quick stop option code (0x605A): 5-8 stay in QUICK STOP ACTIVE, where an
    #: enable-operation controlword re-enables them; 0-4 fall to SWITCH ON DISABLED once stopped
    quick_stop_option: int = Field(default=6, ge=0, le=8)
    faults: list[SimFault] = []

    @model_validator(mode="after")
    def _distinct(self):
        nodes = [d.node for d in self.drives] + ([self.controller.node] if self.controller else [])
        if len(set(nodes)) != len(nodes):
            raise ValueError("drives and controller: node ids must be distinct")
        return self
