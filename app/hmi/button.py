"""Physical start buttons for the cell screen, chosen by the config's ``button.type``.

Each kind lives in its own module and is imported only when chosen, so a CAN-button cell needs no
ur_rtde and a UR-input cell needs no python-can.
"""

from __future__ import annotations

from app.hmi.service import CellService


def start_button_listener(settings, service: CellService):
    """The listener for the config's ``button`` section; ``close()`` it when serving ends."""
    if settings.type == "ur_input":
        from app.hmi.ur_button import URInputButton

        return URInputButton(settings.host, settings.input, settings.poll_s, service)
    import can

    from app.hmi.can_button import ButtonListener

    kwargs = {"interface": settings.interface, "channel": settings.channel}
    if settings.bitrate:
        kwargs["bitrate"] = settings.bitrate
    return ButtonListener(can.Bus(**kwargs), settings.can_id, service)
