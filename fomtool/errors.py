"""The one exception type that reaches a user as a single line on stderr, and that line."""

from __future__ import annotations

import errno


class FomtoolError(Exception):
    """Bad input or an unusable workspace: the message is what the user reads."""


def error_line(e: BaseException) -> str:
    """One line for any failure: ours as written, an OS error with its path and cause."""
    if isinstance(e, FomtoolError):
        text = str(e)
    elif isinstance(e, OSError):
        text = _os_error(e)
    elif isinstance(e, MemoryError):
        text = "out of memory: ask for less (smaller counts, fewer or smaller images)"
    else:
        first = next((ln for ln in str(e).splitlines() if ln.strip()), "")[:300]
        text = f"unexpected {type(e).__name__}: {first}"
        text += " (run with FOMTOOL_DEBUG=1 for the traceback)"
    return " ".join(text.split()) or type(e).__name__


def _os_error(e: OSError) -> str:
    cause = e.strerror or str(e) or type(e).__name__
    path = e.filename
    if path is None:
        return cause
    if e.filename2 is not None:
        return f"{path} -> {e.filename2}: {cause}"
    hint = {
        errno.EACCES: " (is the workspace read-only?)",
        errno.EROFS: " (a read-only file system)",
        errno.EPERM: " (is the workspace read-only?)",
        errno.ENOSPC: " (the disk is full)",
        errno.EDQUOT: " (the disk quota is used up)",
    }.get(e.errno or 0, "")
    return f"{path}: {cause}{hint}"


class Terminated(KeyboardInterrupt):
    """SIGTERM (`timeout`, systemd, `docker stop`): handled wherever Ctrl-C is."""
