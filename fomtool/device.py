"""Where torch runs: a `--device` or `segmenter.device` value checked against this machine,
so an absent GPU is one line naming the setting, not a CUDA traceback."""

from __future__ import annotations

import torch

from fomtool.errors import FomtoolError


def resolve_device(spec: str, what: str = "--device", local_rank: int = 0) -> torch.device:
    """auto: the GPU (`cuda:<local_rank>`, torchrun's rank on this node) when torch sees one,
    else the CPU; cpu, cuda and cuda:N as given, once this machine has that GPU."""
    spec = str(spec).strip()
    if spec == "auto":
        return torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
    try:
        device = torch.device(spec)
    except (RuntimeError, ValueError):
        raise FomtoolError(f"{what} {spec!r}: use auto, cpu, cuda or cuda:N") from None
    if device.type == "cuda":
        n = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if n == 0:
            raise FomtoolError(f"{what} {spec}: CUDA is not available on this machine (torch "
                               f"{torch.__version__} sees no GPU); use cpu or auto")  # fmt: skip
        if device.index is not None and device.index >= n:
            raise FomtoolError(f"{what} {spec}: this machine has {n} CUDA GPU"
                               f"{'s' if n > 1 else ''}, cuda:0 to cuda:{n - 1}")  # fmt: skip
    elif device.type != "cpu":
        raise FomtoolError(f"{what} {spec!r}: use auto, cpu, cuda or cuda:N")
    return device
