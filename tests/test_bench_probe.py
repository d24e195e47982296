"""fomtool/diagnostics/probe_lookalikes.py's probe: within-group accuracy on features of known
content."""

from __future__ import annotations

import torch

from fomtool.diagnostics import probe_lookalikes

GROUPS = ["a", "a", "b", "b", "b", None]  # two groups and an FO without look-alikes


def _data(n: int = 60):
    g = torch.Generator().manual_seed(0)
    y = torch.arange(n) % len(GROUPS)
    test = torch.arange(n) >= n // 2
    return y, test, g


def test_features_that_name_the_fo_score_one_and_chance_is_one_over_group_size():
    y, test, g = _data()
    z = torch.nn.functional.one_hot(y, len(GROUPS)).float() + 0.01 * torch.randn(
        len(y), 6, generator=g
    )
    out = probe_lookalikes.probe(z, y, test, GROUPS)
    assert out["accuracy"] == 1.0
    # scored: the 25 test rows of grouped FOs; group a (2 of 6 labels) at 1/2, group b at 1/3
    assert out["n"] == 25 and abs(out["chance"] - (10 / 2 + 15 / 3) / 25) < 1e-3


def test_features_that_only_name_the_group_score_near_chance():
    y, test, g = _data(600)
    group_id = torch.tensor([{"a": 0, "b": 1, None: 2}[GROUPS[int(i)]] for i in y])
    z = torch.nn.functional.one_hot(group_id, 3).float() + 0.01 * torch.randn(
        len(y), 3, generator=g
    )
    out = probe_lookalikes.probe(z, y, test, GROUPS)
    assert abs(out["accuracy"] - out["chance"]) < 0.1
