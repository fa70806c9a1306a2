"""pivotctl's commands that live in modules of their own, and what they share with ``pivotctl.cli``."""
