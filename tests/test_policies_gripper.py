"""The gripper's representation (`--set gripper=binary`): labels and executed commands at the
open or closed end of the training range; `width` (the default) leaves both as recorded."""

from __future__ import annotations

import pytest
import torch

from fomtool.errors import FomtoolError
from fomtool.policies.act import ACTPolicy
from fomtool.policies.act.configuration_act import preset as act_preset
from fomtool.policies.dataset import Normalizer, binary_gripper
from fomtool.policies.diffusion import DiffusionPolicy
from fomtool.policies.diffusion.configuration_diffusion import preset as dp_preset

pytestmark = pytest.mark.usefixtures("one_torch_thread")
OPEN = 0.07


def batch(b: int, t: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    action = torch.randn(b, t, 7, generator=g)
    action[..., -1] = torch.rand(b, t, generator=g) * OPEN  # ramps between closed and open
    return {
        "fsae": torch.randn(b, 4, 8, 16, 16, generator=g).half(),
        "boxes": torch.rand(b, 4, 4, generator=g) * 0.5 + 0.25,
        "present": torch.ones(b, 4, dtype=torch.uint8),
        "state": torch.randn(b, 20, generator=g),
        "action": action,
        "action_is_pad": torch.zeros(b, t, dtype=torch.bool),
    }


def model(kind: str, gripper: str, **extra) -> torch.nn.Module:
    if kind == "dp":
        m = DiffusionPolicy(dp_preset("cpu", down_dims=(16, 32, 64), feature_dim=8,
                                      gripper=gripper, **extra))  # fmt: skip
    else:
        m = ACTPolicy(act_preset("cpu", feature_dim=8, gripper=gripper, **extra))
    actions = torch.cat([torch.randn(50, 6), torch.linspace(0, OPEN, 50)[:, None]], 1)
    m.action_norm.fit(actions)
    m.state_norm.fit(torch.randn(50, 20))
    return m


def open_or_closed(x: torch.Tensor) -> bool:
    return all(abs(v) < 1e-7 or abs(v - OPEN) < 1e-7 for v in x.flatten().tolist())


def test_binary_gripper_snaps_to_the_nearer_end_and_leaves_the_joints():
    norm = Normalizer(7).fit(torch.cat([torch.zeros(2, 6), torch.tensor([[0.0], [OPEN]])], 1))
    a = torch.tensor([[0.1, 0.2, 0.3, 0.4, 0.5, 0.6, g] for g in (0.0, 0.034, 0.036, 0.05, 0.09)])
    out = binary_gripper(a, norm)
    assert out[:, -1].tolist() == pytest.approx([0.0, 0.0, OPEN, OPEN, OPEN])
    assert torch.equal(out[:, :-1], a[:, :-1])


@pytest.mark.parametrize("kind", ["dp", "act"])
def test_binary_trains_on_snapped_labels_and_executes_open_or_closed(kind):
    t = 24 if kind == "dp" else 30
    b = batch(2, t)
    binary, width = model(kind, "binary"), model(kind, "width")
    width.load_state_dict(binary.state_dict())
    snapped = {**b, "action": binary_gripper(b["action"], binary.action_norm)}
    assert not torch.equal(snapped["action"], b["action"])
    for m in (binary, width):
        m.eval()  # no augmentation, no dropout: the labels are the only difference
    with torch.no_grad():
        torch.manual_seed(3)
        loss_binary = float(binary.loss(b))
        torch.manual_seed(3)
        assert float(width.loss(snapped)) == pytest.approx(loss_binary, rel=1e-6)
        torch.manual_seed(3)
        assert float(width.loss(b)) != pytest.approx(loss_binary, rel=1e-6)

        obs = {k: v[:1] for k, v in b.items() if not k.startswith("action")}
        gen = torch.Generator().manual_seed(0)
        binary.reset()
        action, chunk = binary.select_action(obs, generator=gen)
        assert open_or_closed(chunk[..., -1]) and open_or_closed(action[..., -1])
        gen = torch.Generator().manual_seed(0)
        width.reset()
        _, chunk_w = width.select_action(obs, generator=gen)
        assert torch.allclose(chunk[..., :-1], chunk_w[..., :-1])  # the joints as before


def test_act_ensembled_action_is_snapped_too():
    m = model("act", "binary", n_action_steps=0)
    m.eval()
    obs = {k: v[:1] for k, v in batch(1, 30).items() if not k.startswith("action")}
    m.reset()
    for _ in range(3):  # overlapping chunks: the ensemble averages their snapped values
        action, _ = m.select_action(obs)
        assert open_or_closed(action[..., -1])


@pytest.mark.parametrize("make", [dp_preset, act_preset], ids=["dp", "act"])
def test_an_unknown_gripper_mode_is_one_line(make):
    with pytest.raises(FomtoolError, match="gripper must be one of width, binary, got 'wide'"):
        make("cpu", gripper="wide")
