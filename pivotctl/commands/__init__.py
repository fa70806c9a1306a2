"""pivotctl's commands, one module each (``pivotctl.cli`` gathers them into the app), and what they share (``common``)."""
