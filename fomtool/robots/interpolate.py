"""10 Hz policy actions -> 50 Hz arm commands.

The policy gives one target per 100 ms tick; the arm is commanded every 20 ms. Between the
previous target and the new one the commands are spaced linearly and the last one is the
new target exactly, so a held target is held and the arm never overshoots what the policy
asked (the driver's step cap may still keep it behind, docs/robot-io.md).
"""

from __future__ import annotations

import numpy as np

from fomtool.data.episodes import RATE_HZ
from fomtool.errors import FomtoolError

COMMAND_HZ = 50.0
COMMANDS_PER_TICK = round(COMMAND_HZ / RATE_HZ)  # 5
COMMAND_PERIOD_S = 1.0 / COMMAND_HZ


def interpolate(previous: np.ndarray, target: np.ndarray,
                n: int = COMMANDS_PER_TICK) -> np.ndarray:  # fmt: skip
    """(n, d) commands from `previous` (exclusive) to `target` (inclusive): command j (1..n)
    is previous + (target - previous) * j / n."""
    a = np.asarray(previous, dtype=np.float64)
    b = np.asarray(target, dtype=np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise FomtoolError(f"interpolating needs two vectors of one size, got {a.shape} and "
                           f"{b.shape}")  # fmt: skip
    if n < 1:
        raise FomtoolError(f"at least one command per tick, got {n}")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise FomtoolError("the policy's action holds NaN or infinite values")
    frac = np.arange(1, n + 1, dtype=np.float64)[:, None] / n
    out = a + (b - a) * frac
    out[-1] = b  # exactly the target, not a rounding of it
    return out
