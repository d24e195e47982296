"""Waiting on a condition in tests that drive threads (the simulated arm, the CAN bus)."""

from __future__ import annotations

import time


def wait_for(cond, timeout: float = 5.0) -> bool:
    """Poll `cond()` every 10 ms until it holds (True) or `timeout` seconds pass (False)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return False
