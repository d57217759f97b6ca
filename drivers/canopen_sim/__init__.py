"""In-process simulators of a CANopen cell on python-can's ``virtual`` bus: CiA 402 drives, CiA 406
encoders, a TCP controller node (``cell``, ``nodes``) and the ultrasonic rig's firmware (``rig_firmware``).
"""
