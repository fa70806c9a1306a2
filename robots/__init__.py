"""The robot side of pivotctl: position-streaming driver interface, ruckig smoother, mock driver, the ABB
cell's protocols (EGM, a Modbus TCP gripper, the part-angle stream) and their emulator.

Nothing here imports a simulator directly; the mock driver's plant is a backend from ``backends``.
"""

DRIVERS = ("mock", "egm")
"""The drivers ``pivotctl deploy --driver`` can use: the in-process mock, and an ABB cell over EGM, Modbus
TCP and the part-angle stream (``abb_cell``); a real robot's driver joins them as one module."""
