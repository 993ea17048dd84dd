"""The one check every dexsac env applies to an incoming action."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from gymnasium import spaces


def check_action(action, space: spaces.Box, names: Sequence[str] | None = None) -> np.ndarray:
    """`action` as float64 clipped to `space`; ValueError saying what is wrong with it.

    With `names` (one per action entry), a NaN or infinite entry is reported by name.
    """
    shape = space.shape
    try:
        action = np.asarray(action, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"action must be an array of {int(np.prod(shape))} numbers, got {action!r}") from None
    if action.shape != shape:
        raise ValueError(f"action must have shape {shape}, got {action.shape}")
    bad = np.flatnonzero(~np.isfinite(action))
    if bad.size:
        where = f"for joints {', '.join(names[i] for i in bad)}" if names else f"at {bad.tolist()}"
        raise ValueError(f"action has NaN or infinite values {where}")
    return np.clip(action, space.low, space.high)
