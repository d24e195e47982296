"""Training augmentation (fomtool/policies/augment.py): on in training batches, off at
inference (eval mode, select_action, validation); the FSAE grid and its box move together;
the `paper` and `cpu-2h` presets train without the FSAE augmentation (cpu-2h shifts scene
images), and `cpu-2h` is the policy study's recipe."""

from __future__ import annotations

import pytest
import torch

from fomtool.errors import FomtoolError
from fomtool.policies.act import ACTPolicy
from fomtool.policies.act.configuration_act import preset as act_preset
from fomtool.policies.augment import augment, jitter_fsae, shift_images
from fomtool.policies.diffusion import DiffusionPolicy
from fomtool.policies.diffusion.configuration_diffusion import preset as dp_preset
from fomtool.policies.factory import get_policy

pytestmark = pytest.mark.usefixtures("one_torch_thread")
AUG = {"image_shift": 4, "fsae_shift": 1, "box_noise": 0.01, "feature_noise": 0.05}


def batch(b: int, t: int, d: int = 8, size: int = 32) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {
        "fsae": torch.randn(b, 4, d, 16, 16, generator=g).half(),
        "boxes": torch.rand(b, 4, 4, generator=g) * 0.5 + 0.25,
        "present": torch.tensor([[1, 1, 1, 0]] * b, dtype=torch.uint8),
        "images": torch.randint(0, 256, (b, 2, 3, size, size), generator=g, dtype=torch.uint8),
        "state": torch.randn(b, 20, generator=g),
        "action": torch.randn(b, t, 7, generator=g),
        "action_is_pad": torch.zeros(b, t, dtype=torch.bool),
    }


def models() -> list[torch.nn.Module]:
    small = {"down_dims": (16, 32, 64), "feature_dim": 8, "scene_size": 32, "scene_width": 8,
             "state": "pose"}  # the batch's 20-D state
    act = {"feature_dim": 8, "scene_size": 32, "scene_width": 8, "state": "pose"}
    return [DiffusionPolicy(dp_preset("cpu-2h", **small, **AUG)),
            DiffusionPolicy(dp_preset("cpu-2h", vision="scene", **small, **AUG)),
            ACTPolicy(act_preset("cpu-2h", **act, **AUG)),
            ACTPolicy(act_preset("cpu-2h", vision="scene", **act, **AUG))]  # fmt: skip


def features(model: torch.nn.Module, b: dict[str, torch.Tensor]) -> torch.Tensor:
    """What the model's observation encoder makes of `b` as its loss would see it."""
    b = model.augmented(b)
    if isinstance(model, DiffusionPolicy):
        return model.global_condition(b)
    return model._visual_tokens(b)


@pytest.mark.parametrize("i", range(4), ids=["dp", "dp-scene", "act", "act-scene"])
def test_augmentation_is_on_in_training_and_off_at_inference(i):
    model = models()[i]
    b = batch(3, 30 if isinstance(model, ACTPolicy) else 24)
    torch.manual_seed(1)
    model.train()
    assert not torch.equal(features(model, b), features(model, b))  # two training draws
    model.eval()
    with torch.no_grad():
        plain = features(model, b)
        assert torch.equal(plain, features(model, b))
        assert model.augmented(b) is b  # eval mode: the very batch, untouched
    # select_action: the same observation gives the same action, training draws or not
    obs = {k: v[:1] for k, v in b.items() if not k.startswith("action")}
    outs = []
    for _ in range(2):
        model.reset()
        gen = torch.Generator().manual_seed(0)
        outs.append(model.select_action(obs, generator=gen)[0])
    assert torch.equal(outs[0], outs[1])
    # and the training loss does draw: two calls on the same batch differ beyond the model's
    # own noise (ACT's latent sample, DP's timesteps): fixed seeds, augmentation on vs off
    model.train()
    torch.manual_seed(2)
    with_aug = float(model.loss(b).detach())
    for k in ("image_shift", "fsae_shift", "box_noise", "feature_noise"):
        setattr(model.config, k, 0)
    torch.manual_seed(2)
    assert float(model.loss(b).detach()) != with_aug


def test_state_noise_reaches_the_condition_in_training_only():
    """`state_noise`: the normalised state the DP conditions on (ACT's state token) draws noise
    of that sigma while training; in eval it is the state as normalised."""
    small = {"down_dims": (16, 32, 64), "feature_dim": 8}
    model = DiffusionPolicy(dp_preset("cpu", state_noise=0.1, **small))
    b = batch(64, 24)
    state_part = slice(model.config.visual_dim, None)
    model.eval()
    with torch.no_grad():
        clean = model.global_condition(b)[:, state_part]
    assert torch.allclose(clean, model.state_norm(b["state"]))
    model.train()
    torch.manual_seed(0)
    noisy = model.global_condition(b)[:, state_part].detach()
    assert float((noisy - clean).std()) == pytest.approx(0.1, rel=0.1)
    model.config.state_noise = 0.0
    assert torch.equal(model.global_condition(b)[:, state_part].detach(), clean)
    act = ACTPolicy(act_preset("cpu", feature_dim=8, state_noise=0.1))
    bb = batch(2, 30)
    act.eval()
    with torch.no_grad():
        assert torch.equal(act(bb)[0], act(bb)[0])
    act.train()
    torch.manual_seed(0)
    one = act(bb, bb["action"])[0]
    act.config.state_noise = 0.0
    torch.manual_seed(0)
    assert not torch.allclose(one, act(bb, bb["action"])[0])


def test_fsae_grid_and_box_move_together():
    h = torch.zeros(1, 1, 1, 16, 16)
    h[0, 0, 0, 8, 8] = 1.0
    box = torch.tensor([[[0.5, 0.5, 0.32, 0.16]]])
    present = torch.ones(1, 1, dtype=torch.uint8)
    seen = set()
    for seed in range(40):
        torch.manual_seed(seed)
        out, bx = jitter_fsae(h, box, present, 2, 0.0, 0.0)
        y, x = (int(v) for v in torch.nonzero(out[0, 0, 0])[0])
        dx, dy = x - 8, y - 8  # the content's shift in cells
        assert abs(dx) <= 2 and abs(dy) <= 2
        # the box that shows the object so shifted moved the other way by as many cells
        assert bx[0, 0, 0].item() == pytest.approx(0.5 - dx * 0.32 / 16)
        assert bx[0, 0, 1].item() == pytest.approx(0.5 - dy * 0.16 / 16)
        assert bx[0, 0, 2:].tolist() == pytest.approx([0.32, 0.16])
        seen.add((dx, dy))
    assert len(seen) > 10
    # an FO-view not found stays as it is
    out, bx = jitter_fsae(h, box, torch.zeros(1, 1, dtype=torch.uint8), 2, 0.1, 0.5)
    assert torch.equal(out, h) and torch.equal(bx, box)


def test_image_shift_keeps_image_and_mask_aligned():
    torch.manual_seed(0)
    img = torch.arange(16.0).reshape(1, 1, 1, 4, 4).expand(2, 2, 3, 4, 4).contiguous()
    out, mask = shift_images(img, 1, img[:, :, 0])
    assert out.shape == img.shape and mask.shape == (2, 2, 4, 4)
    assert torch.equal(out[:, :, 0], mask)  # the same shift for an image and its mask
    assert any(not torch.equal(out[i, v], img[i, v]) for i in range(2) for v in range(2))


def test_paper_preset_trains_without_augmentation_and_cpu_2h_is_the_study_recipe():
    for name in ("dp", "act", "dp-scene", "act-scene", "dp-s2"):
        spec = get_policy(name)
        paper = spec.make_config("paper", {})
        assert (paper.image_shift, paper.fsae_shift, paper.box_noise,
                paper.feature_noise) == (0, 0, 0.0, 0.0)  # fmt: skip
        assert (paper.state, paper.box_norm) == ("pose", False)
        b = batch(2, 30)
        assert augment(b, paper) == b
        cpu2h = spec.make_config("cpu-2h", {})
        # the study's recipe (docs/policies.md): joints read, boxes normalised where there are
        # boxes to read, the FSAE augmentation off, scene images shifted
        assert (cpu2h.image_shift, cpu2h.fsae_shift, cpu2h.box_noise,
                cpu2h.feature_noise) == (4, 0, 0.0, 0.0)  # fmt: skip
        assert cpu2h.state == "pose+joints" and cpu2h.state_dim == 32
        assert cpu2h.box_norm == spec.vision.fsae  # a scene-level policy reads no box
        if hasattr(cpu2h, "keypoint_frame"):  # the DPs: FSAE's keypoints onto the image
            assert cpu2h.keypoint_frame == ("image" if spec.vision.fsae else "box")
            assert paper.keypoint_frame == "box"
        cpu = spec.make_config("cpu", {})
        # the same network as `cpu` (so `make demo` rolls it out as fast), trained longer
        assert cpu2h.steps > 5 * cpu.steps and cpu2h.scene_size == cpu.scene_size
        assert getattr(cpu2h, "down_dims", None) == getattr(cpu, "down_dims", None)
        assert getattr(cpu2h, "dim_model", None) == getattr(cpu, "dim_model", None)
    # what a user sets is never dropped: a box code asked of a scene-level policy is refused
    with pytest.raises(FomtoolError, match="box_norm codes FSAE's boxes"):
        get_policy("dp-scene").make_config("cpu-2h", {"box_norm": True})
    assert get_policy("act").make_config("cpu-2h", {"box_norm": False}).box_norm is False
    with pytest.raises(FomtoolError, match="keypoint_frame maps FSAE's keypoints"):
        get_policy("dp-s2").make_config("cpu-2h", {"keypoint_frame": "image"})


def test_a_tiny_cpu_2h_policy_runs_end_to_end(tmp_path, cli):
    """What `make demo` does with the preset, at test size: trained with cpu-2h (the study's
    recipe) on oracle masks through the CLI, then rolled out in the simulated lab."""
    import json

    from policy_fixtures import TASK, make_policy_ws

    from fomtool.data import episodes as R
    from fomtool.workspace import Workspace

    ws = make_policy_ws(tmp_path / "ws", episodes=2, seconds=1.5)
    for policy in ("dp", "act"):
        r = cli("train", "--policy", policy, "--task", TASK, "--preset", "cpu-2h", "--masks",
                "oracle", "--steps", "3", "--batch-size", "4", "--threads", "1", "-w", ws,
                "--json")  # fmt: skip
        assert r.exit_code == 0, r.stderr
        meta = json.loads((Workspace.open(ws).root / "policies" / TASK / policy / "run1" /
                           "policy.json").read_text())  # fmt: skip
        assert meta["options"]["preset"] == "cpu-2h"
        assert meta["config"]["state"] == "pose+joints" and meta["config"]["box_norm"] is True
        r = cli("rollout", "--policy", policy, "--task", TASK, "--masks", "oracle", "--episodes",
                "1", "--time-limit", "0.5", "--threads", "1", "-w", ws, "--json")  # fmt: skip
        assert r.exit_code == 0, r.stderr
        folder = Workspace.open(ws).rollout_dir(TASK, f"{policy}-oracle", "demo")
        assert R.read_episode(folder / "episode_000000.mcap").complete
        assert json.loads(r.stdout)["action_steps"] == (16 if policy == "dp" else 0)
    # a point of the training curve: the checkpoint of step 3 (every 1 step: a tenth of 3)
    r = cli("rollout", "--policy", "dp", "--task", TASK, "--masks", "oracle", "--episodes", "1",
            "--time-limit", "0.3", "--threads", "1", "--setting", "distractors", "--step", "2",
            "-w", ws, "--json")  # fmt: skip
    assert r.exit_code == 0, r.stderr
    assert json.loads(r.stdout)["step"] == 2
    # ACT's chunked execution instead of temporal ensembling, chosen at rollout time
    r = cli("rollout", "--policy", "act", "--task", TASK, "--masks", "oracle", "--episodes", "1",
            "--time-limit", "0.5", "--threads", "1", "--setting", "similar", "--action-steps",
            "2", "-w", ws, "--json")  # fmt: skip
    assert r.exit_code == 0, r.stderr
    assert json.loads(r.stdout)["action_steps"] == 2
    assert json.loads(r.stdout)["ensemble_coeff"] is None  # chunks executed: no ensemble
    # the ensemble leaning on the newer chunks, recorded; a resume must keep it
    args = ["rollout", "--policy", "act", "--task", TASK, "--masks", "oracle", "--episodes", "1",
            "--time-limit", "0.3", "--threads", "1", "--setting", "distractors", "-w", ws]
    r = cli(*args, "--ensemble-coeff", "-0.2", "--json")
    assert r.exit_code == 0, r.stderr
    assert json.loads(r.stdout)["ensemble_coeff"] == -0.2
    r = cli(*args, "--episodes", "2", "--resume")
    assert r.exit_code == 1 and "ensemble_coeff differ" in r.stderr
    r = cli(*args, "--ensemble-coeff", "5")
    assert r.exit_code == 1 and "between -1 and 1" in r.stderr
    folder = Workspace.open(ws).rollout_dir(TASK, "act-oracle", "similar")
    raw = R.read_mcap(folder / "episode_000000.mcap")
    chunks = [json.loads(m.data) for m in raw.messages["/policy/chunk"]]
    assert [c["replanned"] for c in chunks] == [True, False, True, False, True]
    # the chunk from its step 1 on (action_offset): the arm heads for step 1 over the tick
    assert all(len(c["actions"]) == 29 for c in chunks if c["replanned"])


def test_act_executes_k_actions_of_each_chunk_or_ensembles():
    model = ACTPolicy(act_preset("cpu", feature_dim=8, n_action_steps=3)).eval()
    obs = {k: v[:1] for k, v in batch(1, 30).items() if not k.startswith("action")}
    model.reset()
    planned, actions = [], []
    for _ in range(7):
        planned.append(model.plans_next)
        action, chunk = model.select_action(obs)
        if chunk is not None:
            first = chunk
        actions.append(action)
        assert torch.equal(action, first[:, (len(actions) - 1) % 3])
    assert planned == [True, False, False, True, False, False, True]
    model.config.n_action_steps = 0  # the paper's: a chunk and the ensemble every step
    model.reset()
    assert all(model.plans_next and model.select_action(obs)[1] is not None for _ in range(3))
    with pytest.raises(FomtoolError, match="n_action_steps"):
        act_preset("cpu", n_action_steps=31)
