"""Operator controls of a stage that works an arm: keys in a terminal, signals, and the exit
status a signal leaves (record-demo, rollout)."""

from __future__ import annotations

import os
import select
import signal
import sys
import threading
from typing import Any

KEYS = {"n": "end", "\n": "end", "\r": "end", "r": "redo", "q": "stop"}
SIGNAL_EXIT_CODES = {"SIGINT": 130, "SIGTERM": 143}  # 128 + the signal number, as shells do


def exit_status(summary: dict[str, Any]) -> int:
    """The exit status of a run of episodes: 130 / 143 when SIGINT / SIGTERM ended it (after
    the clean finish of the episode), else 0."""
    stopped = str(summary.get("stopped_by") or "")
    return SIGNAL_EXIT_CODES.get(stopped.removeprefix("signal "), 0)


class Controls:
    """Keys (`n`/Enter end the episode, `r` re-record, `q` stop; only when stdin is a
    terminal) and SIGINT/SIGTERM (end the episode cleanly, then stop; a second SIGINT aborts).
    Use as a context manager: it restores the terminal and the signal handlers."""

    def __init__(self, keys: bool | None = None):
        self.keys = sys.stdin.isatty() if keys is None else keys
        self.signal: str | None = None
        self._old_term: Any = None
        self._old_handlers: dict[int, Any] = {}

    def __enter__(self) -> Controls:
        if self.keys:
            import termios
            import tty

            fd = sys.stdin.fileno()
            self._old_term = termios.tcgetattr(fd)
            tty.setcbreak(fd)
        if threading.current_thread() is threading.main_thread():
            for s in (signal.SIGINT, signal.SIGTERM):
                self._old_handlers[s] = signal.signal(s, self._on_signal)
        return self

    def __exit__(self, *exc: object) -> None:
        for s, h in self._old_handlers.items():
            signal.signal(s, h)
        if self._old_term is not None:
            import termios

            termios.tcsetattr(sys.stdin.fileno(), termios.TCSADRAIN, self._old_term)

    def _on_signal(self, signum: int, frame: Any) -> None:
        if self.signal is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signal = signal.Signals(signum).name

    def poll(self) -> str | None:
        """'end', 'redo', 'stop' or None, from keys pressed since the last poll."""
        if not self.keys:
            return None
        action = None
        while select.select([sys.stdin], [], [], 0)[0]:
            ch = os.read(sys.stdin.fileno(), 1).decode(errors="ignore").lower()
            if not ch:
                break
            action = KEYS.get(ch, action)
        return action
