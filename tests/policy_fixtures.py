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


def rewrite_meta(path: Path, section: str = "episode_end", drop: str | None = None,
                 **values: str) -> None:
    """Rewrite an episode file with metadata `section` ("episode": how it began, "episode_end":
    how it ended) changed, its messages as they were (less the topics starting with `drop`):
    as if it had been recorded otherwise."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        messages = [(s, ch, m) for s, ch, m in reader.iter_messages()
                    if drop is None or not ch.topic.startswith(drop)]  # fmt: skip
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    metadata[section].update(values)
    out = path.with_suffix(".tmp")
    with open(out, "wb") as f:
        w = Writer(f)
        w.start()
        schemas = {sid: w.register_schema(s.name, s.encoding, s.data)
                   for sid, s in summary.schemas.items()}  # fmt: skip
        channels = {cid: w.register_channel(c.topic, c.message_encoding, schemas[c.schema_id])
                    for cid, c in summary.channels.items()}  # fmt: skip
        w.add_metadata("episode", metadata["episode"])
        for _, ch, m in messages:
            w.add_message(channels[ch.id], m.log_time, m.data, m.publish_time, m.sequence)
        w.add_metadata("episode_end", metadata["episode_end"])
        w.finish()
    out.replace(path)
