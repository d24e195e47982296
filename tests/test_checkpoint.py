"""fomtool.checkpoint: states as safetensors + JSON, read back exactly; kind and version
checked from the header before a tensor is decoded; an older fomtool's pickle read by the
restricted unpickler and converted once; a pickle that would run code refused unrun."""

from __future__ import annotations

import io
import json
import math
import os
import pickle
import shlex
import struct

import numpy as np
import pytest
import torch

from fomtool.checkpoint import (
    load_checkpoint,
    load_state,
    read_state_header,
    save_checkpoint,
    save_state,
)
from fomtool.errors import FomtoolError

KIND = "fomtool-test"


def _state() -> dict:
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, betas=(0.9, 0.95))
    model(torch.randn(4, 3)).sum().backward()
    opt.step()
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda step: 1.0)
    return {
        "model": model.state_dict(), "optimizer": opt.state_dict(),
        "scheduler": sched.state_dict(), "rng": torch.get_rng_state(),
        "config": {"down_dims": (16, 32), "lr": 1e-3, "name": "dp", "none": None, "flag": True},
        "history": [{"epoch": 0, "loss": float("nan"), "score": np.float32(0.5)},
                    {"epoch": 1, "loss": float("inf"), "score": np.float64(0.75)}],
        "tied": {"a": (w := torch.arange(6.0).reshape(2, 3)), "b": w, "view": w[0]},
        "empty": torch.zeros(0), "half": torch.ones(2, dtype=torch.bfloat16),
        "array": np.arange(4, dtype=np.int16), "odd keys": {3: "int key", "__tensor__": 1},
    }  # fmt: skip


def test_a_state_comes_back_exactly(tmp_path):
    state = _state()
    path = save_state(tmp_path / "a.pt", state, KIND, 1)
    back = load_state(path, KIND, 1, "test file")
    assert back["config"] == state["config"] and isinstance(back["config"]["down_dims"], tuple)
    assert math.isnan(back["history"][0]["loss"]) and back["history"][1]["loss"] == math.inf
    assert back["history"][0]["score"] == 0.5 and back["odd keys"] == state["odd keys"]
    assert list(back["optimizer"]["state"]) == [0, 1]  # int keys stay ints
    assert back["optimizer"]["param_groups"][0]["betas"] == (0.9, 0.95)
    assert torch.equal(back["rng"], state["rng"]) and back["half"].dtype == torch.bfloat16
    assert back["array"].dtype == np.int16 and back["array"].tolist() == [0, 1, 2, 3]
    for k in ("a", "b", "view"):  # tensors sharing memory are stored apart, values kept
        assert torch.equal(back["tied"][k], state["tied"][k])
    for k, v in state["optimizer"]["state"][0].items():
        assert torch.equal(back["optimizer"]["state"][0][k], v)
    opt = torch.optim.AdamW(torch.nn.Linear(3, 2).parameters())
    opt.load_state_dict(back["optimizer"])  # a real optimizer takes it
    assert opt.param_groups[0]["lr"] == 1e-3
    # the file is plain safetensors: any tool reads its tensors by their paths in the state
    from safetensors import safe_open

    with safe_open(str(path), "pt") as f:
        assert "optimizer/state/0/exp_avg" in f.keys() and f.metadata()["fomtool.kind"] == KIND


def test_the_header_alone_gives_the_settings(tmp_path):
    path = save_state(tmp_path / "a.pt", _state(), KIND, 1)
    head = read_state_header(path, KIND, 1, "test file")
    assert head["config"]["name"] == "dp" and head["model"] == {"weight": None, "bias": None}


def _header_bytes(path, **change: str) -> None:
    data = path.read_bytes()
    n = struct.unpack("<Q", data[:8])[0]
    header = json.loads(data[8 : 8 + n])
    header["__metadata__"].update(change)
    raw = json.dumps(header).encode()
    path.write_bytes(struct.pack("<Q", len(raw)) + raw + data[8 + n :])


@pytest.mark.parametrize("change,fragment", [
    ({"fomtool.kind": "fomtool-policy"}, "is not a test file: it holds a fomtool-policy"),
    ({"fomtool.version": "3"}, "version 3, newer than this fomtool reads (1)"),
    ({"fomtool.version": "0"}, "version 0, which this fomtool cannot read"),
    ({"fomtool.meta": "{not json"}, "damaged test file"),
])  # fmt: skip
def test_kind_and_version_are_checked_first(tmp_path, change, fragment, monkeypatch):
    path = save_state(tmp_path / "a.pt", _state(), KIND, 1)
    _header_bytes(path, **change)
    import safetensors.torch

    def never(*a, **k):
        raise AssertionError("a tensor was decoded before the header was checked")

    monkeypatch.setattr(safetensors.torch, "load", never)
    with pytest.raises(FomtoolError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        load_state(path, KIND, 1, "test file")


def test_foreign_and_damaged_files_are_one_line(tmp_path):
    from safetensors.torch import save_file

    save_file({"x": torch.zeros(2)}, str(tmp_path / "plain.safetensors"))
    (tmp_path / "text").write_text("hello\n")
    (tmp_path / "folder").mkdir()
    path = save_state(tmp_path / "a.pt", _state(), KIND, 1)
    (tmp_path / "short.pt").write_bytes(path.read_bytes()[:-10])
    cases = {"plain.safetensors": "without fomtool's kind", "text": "neither safetensors",
             "folder": "is a folder", "missing": "no test file", "short.pt": "damaged"}
    for name, fragment in cases.items():
        with pytest.raises(FomtoolError, match=fragment) as e:
            load_state(tmp_path / name, KIND, 1, "test file")
        assert "\n" not in str(e.value) and name in str(e.value)


class _Payload:
    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return os.system, (f"touch {shlex.quote(self.marker)}",)


@pytest.mark.parametrize("bare", [False, True], ids=["torch-zip", "bare-pickle"])
def test_a_pickle_that_would_run_code_is_refused_unrun(tmp_path, bare):
    marker = tmp_path / "PWNED"
    obj = {"format": "old", "x": _Payload(marker)}
    path = tmp_path / "last.pt"
    if bare:
        path.write_bytes(pickle.dumps(obj, protocol=2))
    else:
        torch.save(obj, path)
    with pytest.raises(FomtoolError, match="refused, an old pickle that would import posix.system"):
        load_state(path, KIND, 1, "test file", legacy=lambda old: old)
    with pytest.raises(FomtoolError, match="refused unread"):  # a kind with no old version
        load_state(path, KIND, 1, "test file")
    assert not marker.exists()
    # the payload is live: what fomtool used to do runs it
    torch.load(path, weights_only=False) if not bare else pickle.loads(path.read_bytes())
    assert marker.exists()


def test_an_old_pickle_is_converted_once(tmp_path, caplog):
    state = _state()
    # what an older fomtool pickled: tensors and plain data, and numpy scalars it let in (not
    # arrays: an array's pickle calls numpy's _reconstruct, which is not on the allow-list)
    old = {"format": "old", **{k: v for k, v in state.items() if k not in ("history", "array")},
           "metric": np.float64(0.25)}  # fmt: skip
    buf = io.BytesIO()
    torch.save(old, buf)
    path = tmp_path / "last.pt"
    path.write_bytes(buf.getvalue())

    def convert(o):
        return {k: v for k, v in o.items() if k != "format"} if o.get("format") == "old" else None

    first = load_state(path, KIND, 1, "test file", legacy=convert)
    assert "converted the old pickle" in caplog.text
    assert path.read_bytes()[8:9] == b"{"  # safetensors now
    caplog.clear()
    second = load_state(path, KIND, 1, "test file")  # no legacy path needed any more
    assert not caplog.text
    assert first["metric"] == second["metric"] == 0.25
    for k, v in state["model"].items():
        assert torch.equal(second["model"][k], v)
    other = tmp_path / "other.pt"
    torch.save({"format": "something else"}, other)
    with pytest.raises(FomtoolError, match="an old pickle of something else"):
        load_state(other, KIND, 1, "test file", legacy=convert)


def test_a_read_only_old_file_still_loads(tmp_path, caplog):
    path = tmp_path / "last.pt"
    torch.save({"format": "old", "w": torch.ones(2)}, path)
    calls = []

    def refuse(*a, **k):
        calls.append(1)
        raise OSError(30, "Read-only file system", str(path))

    import fomtool.checkpoint as C

    real = C.save_checkpoint
    C.save_checkpoint = refuse
    try:
        got = load_state(path, KIND, 1, "test file", legacy=lambda o: {"w": o["w"]})
    finally:
        C.save_checkpoint = real
    assert calls and torch.equal(got["w"], torch.ones(2)) and "could not convert" in caplog.text


def test_the_flat_form(tmp_path):
    path = save_checkpoint(tmp_path / "f.st", {"w": torch.ones(3)}, {"a": [1, 2]}, KIND, 2)
    tensors, meta = load_checkpoint(path, KIND, 2, "test file")
    assert torch.equal(tensors["w"], torch.ones(3)) and meta == {"a": [1, 2]}
    with pytest.raises(TypeError, match="cannot hold object"):
        save_state(tmp_path / "g.st", {"x": object()}, KIND, 1)
