"""Checkpoints and training states without pickle: safetensors plus JSON metadata.

People share checkpoints, and `torch.load(weights_only=False)` runs whatever a file's pickle
names (a `__reduce__` payload runs before any format check). So every checkpoint and training
state fomtool writes is a safetensors file: the tensors, and in the header's `__metadata__`
three strings,

    fomtool.kind      what the file is ("fomtool-policy", "fomtool-register-state", ...)
    fomtool.version   the layout's version, an integer
    fomtool.meta      JSON: everything else, a nested state (an optimizer's state dict, a
                      config, a history) with each tensor replaced by its name in the file

The header is read and the kind and version checked before a tensor is decoded; a file that
fails is one `FomtoolError` naming it. Files written by an older fomtool (torch.save pickles)
are read by torch's restricted unpickler (`weights_only=True`: tensors and plain data, plus
the numpy scalar types on the allow-list below), never by pickle itself, then converted in
place once, so the next load is plain safetensors. A pickle that needs anything else is
refused: no fomtool checkpoint ever held it, and loading it would run it.

    save_state(path, state, kind, version)        the nested form (most callers)
    load_state(path, kind, version, what)         -> state
    read_state_header(path, kind, version, what)  -> state with every tensor None (cheap)
    save_checkpoint / load_checkpoint             the flat form: tensors + a JSON dict
"""

from __future__ import annotations

import io
import json
import logging
import math
import struct
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from fomtool.errors import FomtoolError
from fomtool.workspace import atomic_write_bytes

log = logging.getLogger(__name__)

KIND_KEY, VERSION_KEY, META_KEY = "fomtool.kind", "fomtool.version", "fomtool.meta"
# safetensors' own limit on the header (a larger length field is a damaged or foreign file)
MAX_HEADER_BYTES = 100_000_000
# Markers of the JSON skeleton: a one-key object with one of these keys is not a plain dict.
_TENSOR, _ARRAY, _TUPLE = "__tensor__", "__ndarray__", "__tuple__"
_DICT, _FLOAT = "__dict__", "__float__"
_MARKERS = frozenset((_TENSOR, _ARRAY, _TUPLE, _DICT, _FLOAT))
# Beyond torch's default weights_only allow-list (tensors, containers, numbers, strings): the
# numpy scalars an older fomtool let into its pickles (a metric left as np.float64). Data
# constructors only; nothing on the list can call out of the unpickler.
_NP_CORE = getattr(np, "_core", None) or np.core  # numpy 2 renamed it
_LEGACY_NUMPY = [_NP_CORE.multiarray.scalar, np.dtype,
                 *(type(np.dtype(t)) for t in (np.float64, np.float32, np.int64, np.int32,
                                               np.bool_))]  # fmt: skip

Legacy = Callable[[Any], Any]


# ---------------------------------------------------------------------------------------------
# The nested form: any state of dicts, lists, tuples, numbers, strings and tensors


def pack(state: Any) -> tuple[dict[str, Tensor], Any]:
    """(tensors by name, a JSON-able skeleton naming them). Tensor names are their paths in
    the state ("optimizer/state/0/exp_avg"), so the file reads well in any safetensors tool."""
    tensors: dict[str, Tensor] = {}
    storages: set[int] = set()

    def tensor(t: Tensor, name: str) -> str:
        t = t.detach().cpu()
        ptr = t.untyped_storage().data_ptr()
        whole = t.untyped_storage().nbytes() == t.numel() * t.element_size()
        # safetensors refuses tensors that share memory (tied weights, views): copy those
        if not whole or (ptr and ptr in storages) or not t.is_contiguous():
            t = t.clone().contiguous()
        storages.add(t.untyped_storage().data_ptr())
        unique, n = name or "tensor", 1
        while unique in tensors:
            unique, n = f"{name}#{n}", n + 1
        tensors[unique] = t
        return unique

    def enc(x: Any, path: str) -> Any:
        if isinstance(x, Tensor):
            return {_TENSOR: tensor(x, path)}
        if isinstance(x, np.ndarray):
            return {_ARRAY: tensor(torch.from_numpy(np.ascontiguousarray(x)), path)}
        if isinstance(x, np.generic):
            x = x.item()
        if x is None or isinstance(x, (bool, int, str)):
            return x
        if isinstance(x, float):
            return x if math.isfinite(x) else {_FLOAT: repr(x)}  # JSON has no NaN or inf
        if isinstance(x, tuple):
            return {_TUPLE: [enc(v, f"{path}/{i}") for i, v in enumerate(x)]}
        if isinstance(x, list):
            return [enc(v, f"{path}/{i}") for i, v in enumerate(x)]
        if isinstance(x, dict):
            if all(isinstance(k, str) and k not in _MARKERS for k in x):
                return {k: enc(v, f"{path}/{k}" if path else k) for k, v in x.items()}
            # int keys (an optimizer's state), or a key that looks like a marker
            return {_DICT: [[enc(k, path), enc(v, f"{path}/{k}" if path else str(k))]
                            for k, v in x.items()]}  # fmt: skip
        raise TypeError(f"a checkpoint cannot hold {type(x).__name__} (at {path or 'the top'})")

    return tensors, enc(state, "")


def unpack(skeleton: Any, tensors: dict[str, Tensor] | None) -> Any:
    """The state `pack` took apart; tensors=None gives None for every tensor (the header)."""

    def dec(x: Any) -> Any:
        if isinstance(x, list):
            return [dec(v) for v in x]
        if not isinstance(x, dict):
            return x
        if len(x) == 1:
            ((key, value),) = x.items()
            if key in (_TENSOR, _ARRAY):
                if tensors is None:
                    return None
                if value not in tensors:
                    raise ValueError(f"tensor {value!r} is missing")
                t = tensors[value]
                return t.numpy() if key == _ARRAY else t
            if key == _TUPLE:
                return tuple(dec(v) for v in value)
            if key == _DICT:
                return {_hashable(dec(k)): dec(v) for k, v in value}
            if key == _FLOAT:
                return float(value)
        return {k: dec(v) for k, v in x.items()}

    return dec(skeleton)


def _hashable(key: Any) -> Any:
    if isinstance(key, list):
        return tuple(_hashable(k) for k in key)
    return key


def save_state(path: Path, state: Any, kind: str, version: int) -> Path:
    tensors, skeleton = pack(state)
    return save_checkpoint(path, tensors, skeleton, kind, version)


def load_state(path: Path, kind: str, version: int, what: str,
               legacy: Legacy | None = None) -> Any:  # fmt: skip
    """The state of a `save_state` file. `legacy(old)` turns what an older fomtool pickled
    into the state of this version, or returns None when `old` is not one; without it an old
    pickle is refused."""
    tensors, skeleton = load_checkpoint(path, kind, version, what,
                                        None if legacy is None else _packing(legacy))  # fmt: skip
    try:
        return unpack(skeleton, tensors)
    except (ValueError, TypeError, AttributeError) as e:
        raise FomtoolError(f"{path} is a damaged {what} ({e})") from None


def read_state_header(path: Path, kind: str, version: int, what: str,
                      legacy: Legacy | None = None) -> Any:  # fmt: skip
    """The state without its tensors (each None), from the header alone: milliseconds for
    a file of any size. An old pickle is read whole (and converted)."""
    with _open(path, what) as f:
        head = f.read(9)
        if _is_safetensors(head):
            header = _header(f, head, path, what)
            skeleton = _check(header.get("__metadata__"), path, kind, version, what)
            try:
                return unpack(skeleton, None)
            except (ValueError, TypeError, AttributeError) as e:
                raise FomtoolError(f"{path} is a damaged {what} ({e})") from None
    return load_state(path, kind, version, what, legacy)


def _packing(legacy: Legacy) -> Callable[[Any], tuple[dict[str, Tensor], Any] | None]:
    def convert(old: Any) -> tuple[dict[str, Tensor], Any] | None:
        state = legacy(old)
        return None if state is None else pack(state)

    return convert


# ---------------------------------------------------------------------------------------------
# The flat form and the file


def save_checkpoint(path: Path, tensors: dict[str, Tensor], meta: Any, kind: str,
                    version: int) -> Path:  # fmt: skip
    """Write (atomically) tensors and a JSON-able `meta` as one safetensors file."""
    from safetensors.torch import save as st_save

    header = {KIND_KEY: kind, VERSION_KEY: str(int(version)),
              META_KEY: json.dumps(meta, allow_nan=False, separators=(",", ":"))}  # fmt: skip
    return atomic_write_bytes(Path(path), st_save(tensors, metadata=header))


def load_checkpoint(
    path: Path,
    kind: str,
    version: int,
    what: str,
    legacy: Callable[[Any], tuple[dict[str, Tensor], Any] | None] | None = None,
) -> tuple[dict[str, Tensor], Any]:
    """(tensors, meta) of a `save_checkpoint` file, its kind and version checked first.
    `legacy(old)` converts an older fomtool's pickle to (tensors, meta) (None: `old` is not
    one); the file is then rewritten in this format, once: the next load reads safetensors."""
    path = Path(path)
    with _open(path, what) as f:
        data = f.read()
    if not _is_safetensors(data[:9]):
        return _legacy(path, data, kind, version, what, legacy)
    header = _header(io.BytesIO(data), data[:9], path, what)
    meta = _check(header.get("__metadata__"), path, kind, version, what)
    from safetensors import SafetensorError
    from safetensors.torch import load as st_load

    try:
        tensors = st_load(data)
    except (SafetensorError, ValueError, RuntimeError) as e:
        raise FomtoolError(f"{path} is a damaged {what} ({_first_line(e)})") from None
    return tensors, meta


class _open:
    """The file, or one line: missing, a folder."""

    def __init__(self, path: Path, what: str):
        self.path, self.what = Path(path), what

    def __enter__(self) -> io.BufferedReader:
        try:
            self.f = open(self.path, "rb")  # noqa: SIM115 - closed by __exit__
        except FileNotFoundError:
            raise FomtoolError(f"no {self.what} {self.path}") from None
        except IsADirectoryError:
            raise FomtoolError(f"{self.path} is a folder, not a {self.what}") from None
        return self.f

    def __exit__(self, *exc: object) -> None:
        self.f.close()


def _is_safetensors(head: bytes) -> bool:
    """An 8-byte little-endian header length, then the header's JSON object (`head`: the
    first 9 bytes). A torch zip ("PK..") or a pickle ("\\x80..") never fits both."""
    return (len(head) == 9 and head[8:9] == b"{"
            and 2 <= struct.unpack("<Q", head[:8])[0] <= MAX_HEADER_BYTES)  # fmt: skip


def _header(f: Any, head: bytes, path: Path, what: str) -> dict[str, Any]:
    n = struct.unpack("<Q", head[:8])[0]
    f.seek(8)
    raw = f.read(n)
    try:
        header = json.loads(raw)
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise FomtoolError(f"{path} is not a {what} (no safetensors header)") from None
    if not isinstance(header, dict):
        raise FomtoolError(f"{path} is not a {what} (no safetensors header)")
    return header


def _check(metadata: Any, path: Path, kind: str, version: int, what: str) -> Any:
    """The JSON meta, once the header says this is a `kind` file of `version`."""
    metadata = metadata if isinstance(metadata, dict) else {}
    found = metadata.get(KIND_KEY)
    if found is None:
        raise FomtoolError(f"{path} is not a {what}: a safetensors file without fomtool's kind")
    if found != kind:
        raise FomtoolError(f"{path} is not a {what}: it holds a {found}")
    try:
        got = int(metadata.get(VERSION_KEY, ""))
    except ValueError:
        raise FomtoolError(f"{path} is a damaged {what} (version "
                           f"{metadata.get(VERSION_KEY)!r})") from None  # fmt: skip
    if got > version:
        raise FomtoolError(f"{path} is a {what} of version {got}, newer than this fomtool reads "
                           f"({version}): update fomtool")  # fmt: skip
    if got != version:
        raise FomtoolError(f"{path} is a {what} of version {got}, which this fomtool cannot "
                           f"read (it reads {version})")  # fmt: skip
    try:
        return json.loads(metadata.get(META_KEY, ""))
    except json.JSONDecodeError as e:
        raise FomtoolError(f"{path} is a damaged {what} (its metadata: {e})") from None


# ---------------------------------------------------------------------------------------------
# Files of older fomtools: torch.save pickles


def _legacy(path: Path, data: bytes, kind: str, version: int, what: str,
            legacy: Callable[[Any], tuple[dict[str, Tensor], Any] | None] | None
            ) -> tuple[dict[str, Tensor], Any]:  # fmt: skip
    if not (data[:4] == b"PK\x03\x04" or data[:1] == b"\x80"):  # torch's zip, or a bare pickle
        raise FomtoolError(f"{path} is not a {what} (neither safetensors nor an older "
                           "fomtool's checkpoint)")  # fmt: skip
    if legacy is None:
        raise FomtoolError(f"{path} is an old pickle file, not a {what} of this fomtool: "
                           "refused unread")  # fmt: skip
    try:
        with torch.serialization.safe_globals(_LEGACY_NUMPY):
            old = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as e:  # noqa: BLE001 - the restricted unpickler's refusals, damage
        unsafe = _unsafe_globals(data)
        if unsafe:
            raise FomtoolError(
                f"{path}: refused, an old pickle that would import {', '.join(unsafe[:3])} to "
                f"load, which no {what} holds (loading it would run that code): it was not "
                "made by fomtool; delete it, or train it again"
            ) from None
        raise FomtoolError(f"{path} is a damaged old {what} ({_first_line(e)})") from None
    converted = legacy(old)
    if converted is None:
        raise FomtoolError(f"{path} is not a {what} (an old pickle of something else)")
    tensors, meta = converted
    try:  # once: from now on the file is safetensors
        save_checkpoint(path, tensors, meta, kind, version)
        log.warning("converted the old pickle %s %s to safetensors", what, path)
    except (OSError, FomtoolError) as e:
        log.warning("read the old pickle %s %s; could not convert it in place (%s)", what, path,
                    _first_line(e))  # fmt: skip
    return tensors, meta


def _unsafe_globals(data: bytes) -> list[str]:
    try:
        names = torch.serialization.get_unsafe_globals_in_checkpoint(io.BytesIO(data))
    except Exception:  # noqa: BLE001 - a bare pickle or a damaged zip: nothing to name
        names = _pickle_globals(data)
    allowed = {f"{t.__module__}.{t.__qualname__}" for t in _LEGACY_NUMPY}
    return [n for n in names if n not in allowed]


def _pickle_globals(data: bytes) -> list[str]:
    """The globals a bare pickle names, read with pickletools (which runs nothing)."""
    import pickletools

    names, strings = [], []
    try:
        for op, arg, _ in pickletools.genops(io.BytesIO(data)):
            if op.name in ("SHORT_BINUNICODE", "BINUNICODE", "UNICODE"):
                strings.append(arg)
            elif op.name == "GLOBAL":
                names.append(str(arg).replace(" ", "."))
            elif op.name == "STACK_GLOBAL" and len(strings) >= 2:
                names.append(f"{strings[-2]}.{strings[-1]}")
    except Exception:  # noqa: BLE001 - damaged: what was read so far
        pass
    return names


def _first_line(e: BaseException) -> str:
    return next((ln.strip() for ln in str(e).splitlines() if ln.strip()), type(e).__name__)[:200]
