"""The ``plc:`` section of a cell config: the OPC UA server and the digital handshake (docs/plc.md).

Validated with the rest of the config (``app.config.CellConfig.plc``); units in the key names, as there.
"""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)  # as app.config


OPCUA_DEFAULT_ENDPOINT = "opc.tcp://127.0.0.1:4840"


class OpcUaSettings(_Section):
    """The OPC UA server of ``tcpcal serve --opcua`` (docs/plc.md).

    On loopback it serves without security unless a certificate is given. Any other endpoint needs all of
    ``certificate``, ``private_key``, ``trusted_clients``, ``user`` and a password (``password_file``, or
    the ``TCPCAL_OPCUA_PASSWORD`` environment variable; never in this file), and then offers only
    Basic256Sha256 with SignAndEncrypt and a user name and password.
    """

    endpoint: str = OPCUA_DEFAULT_ENDPOINT
    application_uri: str = Field(default="urn:tcpcal:server", min_length=1)  # the server certificate's URI
    certificate: str | None = None  # the server's certificate (DER or PEM)
    private_key: str | None = None  # its private key (PEM), readable by the server's user only
    trusted_clients: str | None = None  # a directory of the client certificates (or their CAs) to trust
    user: str | None = Field(default=None, min_length=1)
    password_file: str | None = None  # one line; readable by the server's user only

    password: None = None  # refused with a reason: never in the config in clear

    @field_validator("password", mode="before")
    @classmethod
    def _no_clear_password(cls, v):
        if v is not None:
            raise ValueError("a password in the config is readable by whoever reads the config; put it in a file "
                             "only the server's user can read (password_file) or in TCPCAL_OPCUA_PASSWORD")
        return v

    @field_validator("endpoint")
    @classmethod
    def _endpoint(cls, v: str) -> str:
        from urllib.parse import urlsplit

        try:
            parts = urlsplit(v)
            port = parts.port
        except ValueError as exc:
            raise ValueError(f"not an endpoint URL ({exc})") from None
        if parts.scheme != "opc.tcp" or not parts.hostname:
            raise ValueError(f"expected opc.tcp://HOST:PORT, not {v!r}")
        if port == 0:
            raise ValueError("the port must not be 0")
        return v


class HandshakeInputs(_Section):
    """Input bits the PLC drives: UR digital inputs 0–17, or bits 0–63 of the CAN command frame."""

    start: int = Field(default=0, ge=0, le=63)  # rising edge: run the job; falling edge: reset the outputs
    abort: int | None = Field(default=None, ge=0, le=63)  # rising edge: stop the robot and end the run


class HandshakeOutputs(_Section):
    """Output bits tcpcal drives: UR digital outputs 0–17, or bits 0–15 of the CAN status frame."""

    busy: int = Field(default=0, ge=0, le=17)
    done: int = Field(default=1, ge=0, le=17)
    error: int = Field(default=2, ge=0, le=17)
    ok: int = Field(default=3, ge=0, le=17)  # with done: within tolerance, written, or passed
    nok: int = Field(default=4, ge=0, le=17)  # with done: drifted, failed its gates, or rejected

    @model_validator(mode="after")
    def _distinct(self):
        bits = self.model_dump()
        if len(set(bits.values())) != len(bits):
            raise ValueError(f"each output needs its own bit, got {bits}")
        return self


class HandshakeSettings(_Section):
    """The digital handshake for PLCs without OPC UA (docs/plc.md has its timing diagram).

    ``ur_io``: the UR controller's digital inputs and outputs over RTDE (0–7 standard, 8–15 configurable,
    16–17 tool). ``can``: the PLC sends a command frame (``command_id``), tcpcal answers with a status frame
    (``status_id``) at every change and every ``status_period_s``.
    """

    type: Literal["ur_io", "can"]
    job: Literal["verify", "calibrate"] = "verify"  # what a rising Start runs
    #: calibrate only: write a result that passed every quality gate without asking (the PLC's Start is the
    #: decision); false: calibrate without writing
    write: bool = False
    inputs: HandshakeInputs = HandshakeInputs()
    outputs: HandshakeOutputs = HandshakeOutputs()
    poll_s: float = Field(default=0.02, gt=0, le=1)  # how often the inputs are read
    min_pulse_s: float = Field(default=0.2, gt=0, le=10)  # Done/Error on at least this long, however early Start fell
    retry_s: float = Field(default=3.0, gt=0, le=60)  # between attempts while the I/O is away
    # ur_io
    host: str = "127.0.0.1"
    upper_range_registers: bool = False  # RTDEIOInterface on input registers 42–47 instead of 18–23
    # can
    interface: str = "socketcan"
    channel: str = "can0"
    bitrate: int | None = None
    command_id: int = Field(default=0x7E1, ge=0, le=0x1FFFFFFF)
    status_id: int = Field(default=0x7E2, ge=0, le=0x1FFFFFFF)
    status_period_s: float = Field(default=0.1, gt=0, le=10)
    #: the PLC sends its command frame cyclically: silent this long (after a first frame), it counts as gone —
    #: the link is reopened and the next frame is a baseline; null for a PLC that sends only on change
    command_timeout_s: float | None = Field(default=1.0, gt=0, le=60)

    @model_validator(mode="after")
    def _consistent(self):
        if self.write and self.job != "calibrate":
            raise ValueError("write: only a calibrate job writes (job: calibrate)")
        inputs = [b for b in (self.inputs.start, self.inputs.abort) if b is not None]
        if len(set(inputs)) != len(inputs):
            raise ValueError("inputs: start and abort need their own bits")
        if self.type == "ur_io" and max(inputs) > 17:
            raise ValueError("inputs: a UR controller has digital inputs 0–17 (0–7 standard, 8–15 configurable, "
                             "16–17 tool)")
        if self.type == "can" and max(self.outputs.model_dump().values()) > 15:
            raise ValueError("outputs: the CAN status frame carries output bits 0–15")
        if self.type == "can" and self.command_id == self.status_id:
            raise ValueError("status_id: must differ from command_id")
        return self


class PlcSettings(_Section):
    """The line's PLC: the OPC UA server (``tcpcal serve --opcua``) and the digital handshake."""

    opcua: OpcUaSettings = OpcUaSettings()
    handshake: HandshakeSettings | None = None
