"""The one base of every error that means bad input, so the CLI can refuse it without importing its module."""

from __future__ import annotations


class InputError(ValueError):
    """A file, name or value the user gave that pivotctl cannot use; the CLI prints it in one line and exits 2."""
