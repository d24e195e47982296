"""torchrun: one process group per stage, ranks that agree on a failure, a clean shutdown.

A stage function decorated with `@collective` runs under torchrun (WORLD_SIZE > 1) inside a
process group that it opens and, on every exit path, closes with a barrier and
`destroy_process_group()`: gloo threads still alive at interpreter exit abort the process
("terminate called without an active exception"). Ranks exchange data only through
`all_gather`, which carries each rank's status with it: a rank that fails sends its error
line in the next exchange instead of its data, so the others raise `PeerFailed` there
instead of waiting in a gather whose partner is gone. Only rank 0 prints (see cli.command).

Even after a clean `destroy_process_group()` a rank could still abort in the interpreter's
teardown (about one CLI run in seven on a loaded 2-core machine): C++ threads of torch and
the libraries it loads meet static destructors (pytorch/pytorch#179291). A rank has nothing
left to do once its stage returned, so the CLI ends it with `exit_rank`, which skips that
teardown.
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
from collections.abc import Callable
from typing import Any, NoReturn, TypeVar

from fomtool.errors import FomtoolError, error_line

F = TypeVar("F", bound=Callable[..., Any])
_OK, _FAILED = "ok", "failed"


class PeerFailed(FomtoolError):
    """Another rank failed; the message is its error line."""


def rank_world() -> tuple[int, int]:
    """(rank, world size) under torchrun, else (0, 1)."""
    world = int(os.environ.get("WORLD_SIZE", "1") or 1)
    rank = int(os.environ.get("RANK", "0") or 0)
    return rank, world


def local_rank() -> int:
    """This process's GPU index on its node under torchrun, else 0."""
    return int(os.environ.get("LOCAL_RANK", "0") or 0)


def barrier() -> None:
    """Wait for every rank (nothing to wait for outside torchrun)."""
    if rank_world()[1] > 1:
        import torch.distributed as dist

        dist.barrier()


def exit_rank(code: object) -> NoReturn:
    """End this torchrun rank now with `code` (a SystemExit code), its output flushed.

    `os._exit` skips atexit handlers and C++ static destructors, where gloo's shutdown race
    lives; every stage writes its files atomically and closes them before it returns."""
    if code is None:
        status = 0
    elif isinstance(code, int):
        status = code
    else:  # SystemExit("message"): Python prints it and exits 1
        print(code, file=sys.stderr)
        status = 1
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            stream.flush()
    os._exit(status)


def init(world: int) -> bool:
    """Join the process group (once); False outside torchrun."""
    if world <= 1:
        return False
    import torch
    import torch.distributed as dist

    if not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        if backend == "nccl":
            torch.cuda.set_device(local_rank())
        dist.init_process_group(backend)
    return True


def _exchange(status: str, payload: Any) -> list[tuple[str, Any]]:
    import torch.distributed as dist

    parts: list[Any] = [None] * dist.get_world_size()
    dist.all_gather_object(parts, (status, payload))
    return parts


def all_gather(obj: Any) -> list[Any]:
    """Every rank's `obj`, in rank order, on every rank; PeerFailed if a rank failed."""
    parts = _exchange(_OK, obj)
    failed = [(r, p) for r, (s, p) in enumerate(parts) if s == _FAILED]
    if failed:
        rank, line = failed[0]
        raise PeerFailed(f"rank {rank}: {line}")
    return [p for _, p in parts]


def _tell(line: str) -> bool:
    """Send this rank's failure; False if the exchange itself failed (a peer is gone)."""
    try:
        _exchange(_FAILED, line)
    except Exception:
        return False
    return True


def _close(barrier: bool) -> None:
    import torch.distributed as dist

    try:
        if barrier:
            dist.barrier()
    finally:
        dist.destroy_process_group()


def collective(fn: F) -> F:
    """Run `fn` in a process group under torchrun (not when called with distributed=False).

    A failure on any rank fails every rank with one message; the group is always destroyed.
    """

    @functools.wraps(fn)
    def run(*args: Any, **kwargs: Any) -> Any:
        _, world = rank_world()
        if world <= 1 or kwargs.get("distributed") is False:
            return fn(*args, **kwargs)
        import torch.distributed as dist

        if dist.is_initialized():
            return fn(*args, **kwargs)  # an outer stage owns the group
        init(world)
        try:
            result = fn(*args, **kwargs)
        except PeerFailed:  # learnt in an exchange: every rank knows already
            _close(barrier=True)
            raise
        except KeyboardInterrupt:  # the peers may be gone: no more collectives
            _close(barrier=False)
            raise
        except Exception as e:
            _close(barrier=_tell(error_line(e)))  # the peers' next exchange tells them
            raise
        try:
            all_gather(None)  # the last word: a rank may have failed after the data exchange
        except PeerFailed:
            _close(barrier=True)
            raise
        except BaseException:
            _close(barrier=False)
            raise
        _close(barrier=True)
        return result

    return run  # type: ignore[return-value]
