"""A tiny workspace for the policy tests: the simulated world, three short recorded
Collect_Can episodes, a random tiny segmenter saved as the workspace's checkpoint, and FO
memories for the episodes' two FOs on it."""

from __future__ import annotations

from pathlib import Path

import torch

TASK, ACTIVE, PASSIVE = "Collect_Can", "red_can_1", "basket"


def write_memory(ws, seg, fo_id: str, seed: int) -> None:
    from fomtool.memory import bank

    g = torch.Generator().manual_seed(seed)
    tokens = torch.randn(32, seg.hidden_size, generator=g)
    valid = torch.zeros(32, dtype=torch.bool)
    valid[:4] = True
    bank.save(ws, bank.Memory(fo_id=fo_id, method="fom", tokens=tokens, valid=valid,
                              phrase="red can", category="can", similar_group=None,
                              backbone_sha256=seg.sha256, image_size=seg.image_size))  # fmt: skip


def make_policy_ws(root: Path, episodes: int = 3, seconds: float = 1.5) -> Path:
    from fomtool.robots.record import record_demos
    from fomtool.seg.config import tiny_segmenter
    from fomtool.sim.world import generate_world, write_world
    from fomtool.workspace import Workspace, settings_toml

    ws = Workspace.create(root)
    write_world(ws, generate_world(0))
    seg = tiny_segmenter(0)
    seg.save(root / "tiny_seg")
    settings = {**ws.settings, "segmenter": {**ws.settings["segmenter"],
                                             "checkpoint": str(root / "tiny_seg")}}  # fmt: skip
    (root / "fomtool.toml").write_text(settings_toml(settings))
    ws = Workspace.open(root)
    record_demos(ws, TASK, ACTIVE, PASSIVE, robot="sim", episodes=episodes, seed=1,
                 max_seconds=seconds, keys=False)  # fmt: skip
    for i, fo in enumerate((ACTIVE, PASSIVE)):
        write_memory(ws, seg, fo, i)
    return root
