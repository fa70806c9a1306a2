"""The robot side of pivotctl: position-streaming driver interface, ruckig smoother, mock driver.

Nothing here imports a simulator directly; the mock driver's plant is a backend from ``backends``.
"""

DRIVERS = ("mock",)
"""The drivers ``pivotctl deploy --driver`` can use; a real robot's driver joins them as one module."""
