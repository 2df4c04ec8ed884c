"""nr3d_clients: the robot side — camera client, chunk executor, CAN bridge, and the simulated Koch-style arm.

Depends on zenoh, OpenCV, python-can and numpy (MuJoCo for ``sim``); never on torch or onnxruntime.
"""

__version__ = "0.1.0"
