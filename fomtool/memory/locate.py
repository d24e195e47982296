"""`fomtool locate --fo ID` with the FO's memory: the same report as the text-prompt locate
(fomtool/seg/locate.py), prompted with the bank's tokens instead of the card's phrase."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from fomtool.data.images import check_image_path, read_image
from fomtool.errors import FomtoolError
from fomtool.memory import bank
from fomtool.workspace import Workspace, check_writable


def check_request(
    ws: Workspace, image_path: Path, fo_id: str | None, no_memory: bool, out: Path | None
) -> None:
    """What locate can refuse before it loads a model: flags that make no sense together, an
    overlay path that is no image file or cannot be written (default: reports/locate/)."""
    if no_memory and not fo_id:
        raise FomtoolError("--no-memory goes with --fo ID (it prompts with the FO card's phrase)")
    target = Path(out) if out else ws.report_dir("locate", f"{Path(image_path).stem}.png")
    check_writable(check_image_path(target, "--out"), "--out")


def has_memory(ws: Workspace, fo_id: str | None, method: str = "fom") -> bool:
    return bool(fo_id) and bank.exists(ws, fo_id, method)


def locate_memory(
    ws: Workspace,
    image_path: Path,
    fo_id: str,
    threshold: float = 0.5,
    out: Path | None = None,
    segmenter: Any = None,
    method: str = "fom",
) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Every accepted detection of the FO's memory in one image, and an overlay picture."""
    from fomtool.seg.locate import check_inputs, report
    from fomtool.seg.sam3 import Segmenter

    image_path = check_inputs(image_path, threshold)
    card = ws.load_card(fo_id)
    image = read_image(image_path)
    seg = segmenter or Segmenter.from_settings(ws.settings["segmenter"])
    memory = bank.load(ws, fo_id, seg, method)
    with torch.no_grad():
        vis = seg.vision(seg.preprocess([image]))
        result = seg.forward(vis, *memory.batch(seg.device))
    prompt = f"memory:{method}:{bank.memory_path(ws, fo_id, method).relative_to(ws.root)}"
    return report(ws, image_path, image, seg, result, threshold, out, fo_id,
                  {"fo": fo_id, "phrase": card.phrase, "prompt": prompt})  # fmt: skip
