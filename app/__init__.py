"""tcpcal: automatic tool-centre-point calibration by ultrasonic ranging."""

__version__ = "0.1.0"
