"""Diffusion Policy and ACT without data: the paper preset's condition sizes, DDIM sampling,
temporal ensembling against hand-computed values, normalisation, EMA."""

from __future__ import annotations

import copy
import math

import pytest
import torch
from diffusers import DDIMScheduler, DDPMScheduler

from fomtool.errors import FomtoolError
from fomtool.policies.act import ACTPolicy, ACTTemporalEnsembler
from fomtool.policies.act.configuration_act import preset as act_preset
from fomtool.policies.dataset import Normalizer
from fomtool.policies.diffusion import DiffusionPolicy
from fomtool.policies.diffusion.configuration_diffusion import preset as dp_preset
from fomtool.policies.diffusion.modeling_diffusion import ddim_sample, ddim_timesteps
from fomtool.policies.factory import FAMILIES
from fomtool.policies.train import EMA

pytestmark = pytest.mark.usefixtures("one_torch_thread")


def fsae_batch(b: int, d: int, t: int) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    return {
        "fsae": torch.randn(b, 4, d, 16, 16, generator=g).half(),
        "boxes": torch.rand(b, 4, 4, generator=g),
        "present": torch.tensor([[1, 1, 1, 0]] * b, dtype=torch.uint8),
        "state": torch.randn(b, 20, generator=g),
        "action": torch.randn(b, t, 7, generator=g),
        "action_is_pad": torch.zeros(b, t, dtype=torch.bool),
    }


def test_paper_dp_condition_is_144_164_292():
    cfg = dp_preset("paper", feature_dim=256)
    assert (cfg.visual_dim, cfg.global_cond_dim, cfg.film_cond_dim) == (144, 164, 292)
    assert (cfg.horizon, cfg.n_action_steps, cfg.num_train_timesteps,
            cfg.num_inference_steps) == (24, 16, 100, 35)  # fmt: skip
    assert (cfg.lr, cfg.weight_decay, cfg.batch_size, cfg.steps) == (1e-3, 1e-5, 16, 150_000)
    # the same condition in the built network (narrow U-Net: the sizes do not depend on it)
    small = dp_preset("paper", feature_dim=256, down_dims=(16, 32, 64))
    model = DiffusionPolicy(small)
    cond = model.global_condition(fsae_batch(2, 256, 24))
    assert cond.shape == (2, 164)
    film = model.unet.down[0][0].film[1]
    assert film.in_features == 292
    # the cpu preset keeps the condition sizes
    assert dp_preset("cpu").film_cond_dim == 292


def test_paper_act_encoder_reads_258_tokens():
    cfg = act_preset("paper", feature_dim=64, dim_feedforward=64, n_vae_encoder_layers=1,
                     n_encoder_layers=1)  # fmt: skip
    assert cfg.encoder_tokens == 258 and cfg.chunk_size == 30 and cfg.kl_weight == 10
    assert (cfg.lr, cfg.weight_decay, cfg.steps, cfg.dim_model) == (1e-4, 1e-3, 100_000, 512)
    model = ACTPolicy(cfg).eval()
    seen = []
    model.encoder[0].register_forward_hook(lambda m, a, o: seen.append(a[0].shape))
    out = model.predict_chunk(fsae_batch(1, 64, 30))
    assert seen == [torch.Size([1, 258, 512])] and out.shape == (1, 29, 7)  # from step 1
    assert act_preset("cpu").encoder_tokens == 258


def test_act_posterior_is_what_the_latent_would_carry_and_zero_is_deployment():
    cfg = act_preset("cpu", feature_dim=8, dim_feedforward=64, n_vae_encoder_layers=1,
                     n_encoder_layers=1)  # fmt: skip
    model = ACTPolicy(cfg).eval()
    batch = fsae_batch(2, 8, 30)
    mu, logvar = model.posterior(batch, batch["action"])
    assert mu.shape == logvar.shape == (2, cfg.latent_dim)
    # the training loss's own encoding: its mean, given the same normalised chunk
    _, mu_train, _ = model(batch, model.normalised_actions(batch["action"], batch["state"]))
    torch.testing.assert_close(mu, mu_train)
    zero, plan = torch.zeros_like(mu), model.predict_chunk(batch)
    torch.testing.assert_close(model.predict_chunk(batch, latent=zero), plan)
    assert not torch.allclose(model.predict_chunk(batch, latent=zero + 3), plan)


def test_ddim_35_steps_give_finite_actions_inside_the_range():
    cfg = dp_preset("cpu", feature_dim=8, down_dims=(16, 32, 64))
    model = DiffusionPolicy(cfg).eval()
    lo, hi = torch.tensor([-1.0, 0, 0, 0, 0, 0, 0.0]), torch.tensor([1.0, 2, 3, 4, 5, 6, 0.07])
    model.action_norm.lo.copy_(lo)
    model.action_norm.hi.copy_(hi)
    batch = fsae_batch(3, 8, 24)
    x = model.sample(batch, steps=35, generator=torch.Generator().manual_seed(1))
    assert x.shape == (3, 24, 7) and torch.isfinite(x).all() and x.abs().max() <= 1.0
    act = model.predict_chunk(batch, generator=torch.Generator().manual_seed(1))
    assert act.shape == (3, 16, 7)
    assert (act >= lo - 1e-5).all() and (act <= hi + 1e-5).all()
    # the executed steps start at the action offset (1): the sample's steps 1..16
    assert torch.allclose(act, model.action_norm.inverse(x[:, 1:17]), atol=1e-6)
    model.config.action_offset = 0
    act0 = model.predict_chunk(batch, generator=torch.Generator().manual_seed(1))
    assert torch.allclose(act0, model.action_norm.inverse(x[:, :16]), atol=1e-6)


def test_ddim_visits_the_whole_schedule_evenly():
    ts = ddim_timesteps(100, 35)
    assert len(ts) == 35 and ts[0] == 99 and ts[-1] == 0 and len(set(ts.tolist())) == 35
    gaps = -torch.diff(ts)
    assert gaps.min() >= 2 and gaps.max() <= 3
    assert ddim_timesteps(100, 100).tolist() == list(range(99, -1, -1))


def test_ddim_with_the_exact_noise_model_lands_on_the_data_mean():
    # data N(0.8, 0.05^2) per dimension: the ideal epsilon model is known in closed form, so
    # DDIM's 35 steps from pure noise must land on the data's mean. diffusers' DDIMScheduler
    # (entering at t = 68) lands at 0.783; deterministic DDIM with few steps narrows the
    # spread (0.038 here), never widens it
    mu, sd = 0.8, 0.05
    schedule = {"num_train_timesteps": 100, "beta_schedule": "squaredcos_cap_v2"}
    alphas = DDPMScheduler(**schedule).alphas_cumprod

    def predict_noise(x: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        a = alphas[t]
        return (1 - a).sqrt() * (x - a.sqrt() * mu) / (a * sd**2 + 1 - a)

    noise = torch.randn(20_000, generator=torch.Generator().manual_seed(0))
    x = ddim_sample(predict_noise, noise, alphas, 35, clip=1.0)
    assert abs(x.mean().item() - mu) < 0.003
    assert 0.6 * sd < x.std().item() < sd
    old = DDIMScheduler(**schedule)
    old.set_timesteps(35)
    y = noise.clone()
    for t in old.timesteps:
        y = old.step(predict_noise(y, t), t, y).prev_sample
    assert abs(y.mean().item() - mu) > 0.01  # the defect the sampler mends


def test_action_offset_bounds_the_executed_steps():
    with pytest.raises(FomtoolError, match="less the action offset"):
        dp_preset("cpu", n_action_steps=24).validate()  # 24 of a 24-step horizon, offset 1
    assert dp_preset("cpu", n_action_steps=24, action_offset=0).validate().n_action_steps == 24
    with pytest.raises(FomtoolError, match="action_offset must be 0 or 1"):
        act_preset("cpu", action_offset=2).validate()
    with pytest.raises(FomtoolError, match="less the action offset"):
        act_preset("cpu", n_action_steps=30).validate()


@pytest.mark.parametrize("c", [0.5, -0.5])  # the older chunks weigh more, or the newer
def test_temporal_ensembling_against_hand_computed_values(c):
    k = 3
    w = [math.exp(-c * i) for i in range(k)]
    chunks = [torch.tensor([[[10.0], [11.0], [12.0]]]), torch.tensor([[[20.0], [21.0], [22.0]]]),
              torch.tensor([[[30.0], [31.0], [32.0]]]), torch.tensor([[[40.0], [41.0], [42.0]]])]
    ens = ACTTemporalEnsembler(c, k)
    got = [float(ens.update(ch)[0, 0]) for ch in chunks]
    # time t gets every chunk's prediction for t, the oldest weighted w[0]
    want = [
        10.0,
        (11 * w[0] + 20 * w[1]) / (w[0] + w[1]),
        (12 * w[0] + 21 * w[1] + 30 * w[2]) / sum(w),
        (22 * w[0] + 31 * w[1] + 40 * w[2]) / sum(w),
    ]
    assert got == pytest.approx(want, rel=1e-6)
    ens.reset()
    assert float(ens.update(chunks[3])[0, 0]) == 40.0


def test_normalizer_maps_to_minus_one_one_and_back():
    x = torch.tensor([[0.0, 5.0, 2.0], [10.0, 5.0, 4.0], [5.0, 5.0, 3.0]])
    n = Normalizer(3).fit(x)
    y = n(x)
    assert y.min() >= -1 and y.max() <= 1
    torch.testing.assert_close(y[:, 0], torch.tensor([-1.0, 1.0, 0.0]))
    torch.testing.assert_close(y[:, 1], torch.zeros(3) - 1)  # a constant: no division by 0
    torch.testing.assert_close(n.inverse(y), x)


def test_ema_follows_the_weights():
    m = torch.nn.Linear(2, 1)
    w0 = m.weight.detach().clone()
    ema = EMA(m, power=0.75, max_decay=0.9999)
    with torch.no_grad():
        m.weight.fill_(1.0)
    ema.update(m)  # step 1: decay 1 - (1 + 1)^-0.75
    d = 1 - 2**-0.75
    torch.testing.assert_close(ema.module.weight, d * w0 + (1 - d) * 1.0)
    ema2 = EMA(torch.nn.Linear(2, 1), 0.75, 0.9999)
    ema2.load_state_dict(ema.state_dict())
    torch.testing.assert_close(ema2.module.weight, ema.module.weight)
    assert ema2.step == 1


@pytest.mark.parametrize("family", ["diffusion", "act"])
def test_the_fused_optimizer_steps_as_the_per_tensor_one(family):
    fam = FAMILIES[family]
    cfg = fam.make_config("fsae", "cpu", {})
    torch.manual_seed(0)
    a = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 2))
    b = copy.deepcopy(a)
    opt_a = fam.optimizer(a, cfg)
    assert opt_a.param_groups[0]["fused"] is True  # one kernel, not a loop over the tensors
    opt_b = type(opt_a)(b.parameters(), **{k: v for k, v in opt_a.defaults.items()
                                           if k in ("lr", "betas", "weight_decay")}, foreach=False)
    for _ in range(3):
        x = torch.randn(5, 3)
        for m, opt in ((a, opt_a), (b, opt_b)):
            opt.zero_grad()
            m(x).pow(2).sum().backward()
            opt.step()
    for p, q in zip(a.parameters(), b.parameters(), strict=True):
        torch.testing.assert_close(p, q)


def test_settings_are_checked():
    with pytest.raises(FomtoolError, match="not a setting"):
        FAMILIES["diffusion"].make_config("fsae", "cpu", {"bogus": 1})
    with pytest.raises(FomtoolError, match="must be int"):
        FAMILIES["act"].make_config("fsae", "cpu", {"chunk_size": "long"})
    with pytest.raises(FomtoolError, match="must divide"):
        FAMILIES["diffusion"].make_config("fsae", "cpu", {"horizon": 25})
    dp = FAMILIES["diffusion"]
    assert dp.make_config("fsae", "cpu", {"down_dims": [8, 16, 32]}).down_dims == (8, 16, 32)
