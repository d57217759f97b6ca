"""The cell screen (``tcpcal serve``): one Calibrate button, live progress, accept/reject, abort."""
