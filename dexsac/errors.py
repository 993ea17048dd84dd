"""The one exception type for user-facing mistakes the command line reports in a single line."""

from __future__ import annotations


class DexsacError(Exception):
    """A problem the user can fix (a missing run, a corrupt checkpoint, a run that would be overwritten)."""
