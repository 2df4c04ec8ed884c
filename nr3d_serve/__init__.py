"""nr3d_serve: the NoReal3D inference service (onnxruntime, FastAPI, Zenoh).

Importing this package is light: ``spec``, ``protocol`` and ``errors`` depend on numpy only and are shared
with the robot-side clients. The service itself is ``nr3d_serve.app:app``.
"""

__version__ = "0.1.0"
