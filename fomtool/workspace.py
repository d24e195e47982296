"""The workspace: one directory holding every stage's plain files (see README, "Workspace").

Everything that touches the layout goes through here, so paths are spelled once:
settings (`fomtool.toml`), FO identity cards (`fos/<id>/fo.json`) and atomic writes.
"""

from __future__ import annotations

import contextlib
import copy
import datetime as dt
import glob
import hashlib
import json
import math
import os
import re
import shutil
import tempfile
import tomllib
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from fomtool.errors import FomtoolError

SETTINGS_FILE = "fomtool.toml"
SLUG = re.compile(r"^[a-z0-9][a-z0-9_]{0,63}$")
CATEGORIES = ("can", "cup", "lid", "box")

# Every setting with its default. `fomtool.toml` may override any of them; an unknown key is
# an error, so a typo never silently falls back to a default.
DEFAULT_SETTINGS: dict[str, dict[str, Any]] = {
    "segmenter": {
        "checkpoint": "builtin",  # "builtin" or a local SAM3 checkpoint directory
        "image_size": 0,  # 0: the checkpoint's own (builtin: its training size; SAM3: 504)
        "device": "auto",  # auto | cpu | cuda | cuda:N
        "dtype": "fp32",  # fp32 | bf16
    },
    "capture": {
        "camera": "0",  # index, /dev/video path, video file, image folder, or "sim"
        "width": 1280,
        "height": 720,
        "fps": 30.0,
        "fourcc": "MJPG",  # the D405 colour node wants "YUYV"
        "count": 60,
        "interval": 0.5,  # seconds between kept frames from a live camera
        # variance of the Laplacian (most detailed tiles, <= 640 px) below this is "blurred"
        "blur_threshold": 20.0,
        "duplicate_threshold": 4.0,  # mean abs. difference (0-255) below this is a duplicate
    },
    "robot": {
        "kind": "sim",  # sim | piper
        "can_channel": "can0",
    },
    "cameras": {
        "static": "sim",
        "wrist": "sim",
        "width": 640,
        "height": 480,
        "fps": 30.0,
        "fourcc": "YUYV",
    },
}

MAX_IMAGE_SIZE = 1008
# What a setting's value must satisfy beyond its type, said as the error says it.
SETTING_RULES: dict[str, tuple[str, Any]] = {
    # the heads' grid is image_size / 14, at least 2 cells; above 1008 (SAM3's own training
    # size) the vision pass asks for tens of GB
    "segmenter.image_size": (
        f"0 (the checkpoint's own size) or a multiple of 14 from 28 to {MAX_IMAGE_SIZE}",
        lambda v: v == 0 or (v % 14 == 0 and 28 <= v <= MAX_IMAGE_SIZE),
    ),
    "capture.camera": ("not empty", lambda v: v.strip() != ""),
    "capture.width": (">= 1", lambda v: v >= 1),
    "capture.height": (">= 1", lambda v: v >= 1),
    "capture.fps": ("> 0", lambda v: math.isfinite(v) and v > 0),
    "capture.count": (">= 1", lambda v: v >= 1),
    "capture.interval": (">= 0", lambda v: math.isfinite(v) and v >= 0),
    "capture.blur_threshold": (">= 0", lambda v: math.isfinite(v) and v >= 0),
    "capture.duplicate_threshold": (">= 0", lambda v: math.isfinite(v) and v >= 0),
    "robot.kind": ("sim or piper", lambda v: v in ("sim", "piper")),
    "robot.can_channel": ("a CAN interface name, e.g. can0", lambda v: v.strip() != ""),
    "cameras.width": (">= 1", lambda v: v >= 1),
    "cameras.height": (">= 1", lambda v: v >= 1),
    "cameras.fps": ("> 0", lambda v: math.isfinite(v) and v > 0),
}


def now_iso() -> str:
    return dt.datetime.now(dt.UTC).replace(microsecond=0).isoformat()


# ---------------------------------------------------------------------------------------------
# Atomic writes: a reader sees the old file or the new one, never half of either.


def umask() -> int:
    """The process umask, read without changing it (os.umask can only set)."""
    with contextlib.suppress(OSError, ValueError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _temp_prefix(name: str) -> str:
    # the pid says whose temporary it is: one of a dead process is stale (see _remove_stale)
    return f".{name}.{os.getpid()}."


def _remove_stale(parent: Path, name: str) -> None:
    """Temporaries of `name` left by a killed run (SIGKILL, power loss): nobody will finish them."""
    for tmp in parent.glob(f".{glob.escape(name)}.*.tmp"):
        pid = tmp.name[len(name) + 2 :].split(".", 1)[0]
        if pid.isdigit() and _alive(int(pid)):
            continue
        if tmp.is_dir() and not tmp.is_symlink():
            shutil.rmtree(tmp, ignore_errors=True)
        else:
            with contextlib.suppress(OSError):
                tmp.unlink()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def atomic_write_bytes(path: Path, data: bytes) -> Path:
    path = check_links(Path(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale(path.parent, path.name)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=_temp_prefix(path.name), suffix=".tmp")
    try:
        with naming(path), os.fdopen(fd, "wb") as f:
            os.fchmod(f.fileno(), 0o666 & ~umask())  # mkstemp's 0600 would ignore the umask
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise
    return path


@contextlib.contextmanager
def naming(path: Path) -> Iterator[None]:
    """An OSError of a write names no file (a full disk says only "No space left on device"):
    give it `path`, so its one line says which file it was."""
    try:
        yield
    except OSError as e:
        if e.filename is not None or e.errno is None:
            raise
        raise OSError(e.errno, e.strerror or os.strerror(e.errno), str(path)) from None


def atomic_write_text(path: Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: Path, obj: Any) -> Path:
    return atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def file_sha256(path: Path) -> str:
    """sha256 of a file, cached in a `<file>.sha256` sidecar keyed by size and mtime."""
    st = path.stat()
    key = {"size": st.st_size, "mtime_ns": st.st_mtime_ns}
    sidecar = path.with_name(path.name + ".sha256")
    try:
        cached = json.loads(sidecar.read_text())
        if {k: cached.get(k) for k in key} == key:
            return str(cached["sha256"])
    except (OSError, ValueError, KeyError):
        pass
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 22), b""):
            h.update(chunk)
    digest = h.hexdigest()
    try:
        atomic_write_json(sidecar, {**key, "sha256": digest})
    except (OSError, FomtoolError):
        pass  # a read-only install (or a link out of a workspace) re-hashes: ~0.1 s for 20 MB
    return digest


def read_json(path: Path, what: str = "file") -> Any:
    path = Path(path)
    try:
        return json.loads(path.read_text("utf-8"))
    except FileNotFoundError:
        raise FomtoolError(f"{what} not found: {path}") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise FomtoolError(f"{what} is not valid JSON: {path} ({e})") from None


def check_writable(path: Path, what: str = "output folder") -> Path:
    """Fail now, not after the work, when `path` (or the folder that would hold it) is
    read-only: a probe file is created and removed (os.access is blind to root, mounts)."""
    path = check_links(Path(path))
    existing = next((p for p in (path, *path.parents) if p.exists()), Path("."))
    folder = existing.parent if existing == path and not path.is_dir() else existing
    if not folder.is_dir():
        raise FomtoolError(f"{what} {path}: {folder} is a file, not a folder")
    try:
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".fomtool-probe.", suffix=".tmp")
    except OSError as e:
        raise FomtoolError(f"{what} {path} cannot be written: {e.strerror}") from None
    os.close(fd)
    os.unlink(probe)
    return path


@contextlib.contextmanager
def atomic_dir(path: Path) -> Iterator[Path]:
    """Build a directory in a sibling temp dir; swap it in only if the block succeeds.

    An interrupted or failed stage leaves the previous directory untouched.
    """
    path = check_links(Path(path))
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale(path.parent, path.name)
    tmp = Path(tempfile.mkdtemp(dir=path.parent, prefix=_temp_prefix(path.name), suffix=".tmp"))
    try:
        tmp.chmod(0o777 & ~umask())  # mkdtemp's 0700 would ignore the umask
        yield tmp
        old = path.with_name(f".{path.name}.old")
        _remove_entry(old)  # a swap an earlier run could not finish
        if os.path.lexists(path):
            os.replace(path, old)
        try:
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.replace(old, path)  # the previous output back in its place
            raise
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    with contextlib.suppress(OSError):
        _remove_entry(old)


def remove_path(path: Path) -> bool:
    """Delete a file or a folder of a stage's own (a memory, a training state, an episode to
    run again), once no link on its way leads out of the workspace; a link is removed itself,
    not what it points at. False when there was nothing."""
    path = check_links(Path(path))
    existed = os.path.lexists(path)
    _remove_entry(path)
    return existed


def _remove_entry(path: Path) -> None:
    """Remove a file, a folder or a symbolic link itself (never what a link points at:
    rmtree refuses links, and following one would delete outside the workspace)."""
    if path.is_symlink() or path.is_file():
        path.unlink()
    elif path.is_dir():
        shutil.rmtree(path)


# ---------------------------------------------------------------------------------------------
# Symbolic links: no stage writes, replaces or deletes through a link inside a workspace that
# points outside it (a shared folder, someone's home). The writers above get only a path, so
# every Workspace records its root here and `check_links` finds the workspace a path is in.

_ROOTS: set[str] = set()


def check_links(path: Path) -> Path:
    """`path`, once no component of it below its workspace's root is a symbolic link that
    leads outside that workspace; else one FomtoolError naming the link."""
    full = os.path.abspath(path)
    roots = [r for r in _ROOTS if full == r or full.startswith(r.rstrip(os.sep) + os.sep)]
    if not roots:
        return path
    root = max(roots, key=len)  # a workspace inside another: the inner one
    real_root = os.path.realpath(root)
    here = root
    for part in Path(os.path.relpath(full, root)).parts:
        if part == os.curdir:
            continue
        here = os.path.join(here, part)
        if os.path.islink(here):
            target = os.path.realpath(here)
            if os.path.commonpath([target, real_root]) != real_root:
                raise FomtoolError(
                    f"{here} is a symbolic link to {target}, outside the workspace {root}: "
                    "fomtool writes nothing through it; replace the link by a folder or a file"
                )
        elif not os.path.exists(here):
            break  # nothing further down exists yet: no link either
    return path


# ---------------------------------------------------------------------------------------------
# FO identity cards


def check_slug(fo_id: str, what: str = "FO id") -> str:
    if not SLUG.match(fo_id or ""):
        raise FomtoolError(
            f"invalid {what} {fo_id!r}: use lower-case letters, digits and '_'"
            " (e.g. red_wontae_can)"
        )
    return fo_id


@dataclass
class FOCard:
    """`fos/<id>/fo.json`: who an FO is. The phrase is its concept ("red can"), shared by
    every member of its similar group; the id is what tells them apart."""

    id: str
    phrase: str
    category: str
    similar_group: str | None = None
    notes: str = ""
    created: str = field(default_factory=now_iso)
    updated: str = field(default_factory=now_iso)
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "card") -> FOCard:
        if not isinstance(d, dict):
            raise FomtoolError(f"malformed FO card {source}: expected a JSON object")
        missing = [k for k in ("id", "phrase", "category") if not d.get(k)]
        if missing:
            raise FomtoolError(f"malformed FO card {source}: missing {', '.join(missing)}")
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        for key in ("id", "phrase", "category", "notes"):
            if key in known and not isinstance(known[key], str):
                raise FomtoolError(f"malformed FO card {source}: {key!r} must be a string")
        check_slug(known["id"])
        return cls(**known)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ---------------------------------------------------------------------------------------------
# Settings


def _merge_settings(user: dict[str, Any], source: str) -> dict[str, dict[str, Any]]:
    merged = copy.deepcopy(DEFAULT_SETTINGS)
    for section, values in user.items():
        if section not in merged:
            raise FomtoolError(f"{source}: unknown section [{section}]")
        if not isinstance(values, dict):
            raise FomtoolError(f"{source}: [{section}] must be a table")
        for key, value in values.items():
            if key not in merged[section]:
                raise FomtoolError(f"{source}: unknown setting {section}.{key}")
            default = merged[section][key]
            ok = isinstance(value, type(default)) or (
                isinstance(default, float) and isinstance(value, int)
            )
            if not ok or isinstance(value, bool) != isinstance(default, bool):
                raise FomtoolError(
                    f"{source}: {section}.{key} must be {type(default).__name__}, got {value!r}"
                )
            rule = SETTING_RULES.get(f"{section}.{key}")
            if rule and not rule[1](value):
                raise FomtoolError(f"{source}: {section}.{key} must be {rule[0]}, got {value!r}")
            merged[section][key] = value
    return merged


def settings_toml(settings: dict[str, dict[str, Any]] | None = None) -> str:
    """Serialise settings (flat tables of str/int/float/bool) as TOML."""
    settings = settings or DEFAULT_SETTINGS
    lines = ["# fomtool workspace settings; see `man fomtool` for every key.", ""]
    for section, values in settings.items():
        lines.append(f"[{section}]")
        for key, value in values.items():
            lines.append(f"{key} = {json.dumps(value)}")
        lines.append("")
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# The workspace


class Workspace:
    """Paths and cards of one workspace directory. Open with `Workspace.open(path)`."""

    def __init__(self, root: Path, settings: dict[str, dict[str, Any]]):
        self.root = Path(root)
        self.settings = settings
        _ROOTS.add(os.path.abspath(self.root))

    @classmethod
    def open(cls, path: str | os.PathLike[str] = ".") -> Workspace:
        root = Path(path).expanduser()
        if root.exists() and not root.is_dir():
            raise FomtoolError(f"workspace {str(root)!r} is a file, not a folder")
        if not root.is_dir():
            raise FomtoolError(
                f"workspace {str(root)!r} does not exist; create it with `fomtool init {root}`"
            )
        settings_path = root / SETTINGS_FILE
        user: dict[str, Any] = {}
        if settings_path.is_dir():
            raise FomtoolError(f"{settings_path} is a folder; the settings file must be a file")
        if settings_path.exists():
            try:
                user = tomllib.loads(settings_path.read_text("utf-8"))
            except tomllib.TOMLDecodeError as e:
                raise FomtoolError(f"{settings_path}: not valid TOML ({e})") from None
            except UnicodeDecodeError as e:
                raise FomtoolError(
                    f"{settings_path}: not UTF-8 text (byte {e.start}); save it as UTF-8"
                ) from None
        return cls(root, _merge_settings(user, str(settings_path)))

    @classmethod
    def create(cls, path: str | os.PathLike[str] = ".") -> Workspace:
        """Create the directory (and a default `fomtool.toml`) if missing, then open it."""
        root = Path(path).expanduser()
        for p in (root, *root.parents):
            if p.exists():
                if not p.is_dir():
                    what = "is a file" if p == root else f"is inside {str(p)!r}, a file"
                    raise FomtoolError(f"cannot create workspace {str(root)!r}: it {what}")
                break
        root.mkdir(parents=True, exist_ok=True)
        if not (root / SETTINGS_FILE).exists():
            atomic_write_text(root / SETTINGS_FILE, settings_toml())
        return cls.open(root)

    # -- layout ---------------------------------------------------------------------------
    @property
    def fos_dir(self) -> Path:
        return self.root / "fos"

    def fo_dir(self, fo_id: str) -> Path:
        return self.fos_dir / check_slug(fo_id)

    def captures_dir(self, fo_id: str) -> Path:
        return self.fo_dir(fo_id) / "captures"

    def cutouts_dir(self, fo_id: str) -> Path:
        return self.fo_dir(fo_id) / "cutouts"

    @property
    def backgrounds_dir(self) -> Path:
        return self.root / "backgrounds"

    def scenes_dir(self, fo_id: str) -> Path:
        return self.root / "scenes" / check_slug(fo_id)

    @property
    def memory_dir(self) -> Path:
        return self.root / "memory"

    def memory_path(self, fo_id: str) -> Path:
        return self.memory_dir / f"{check_slug(fo_id)}.safetensors"

    def testset_dir(self, name: str) -> Path:
        # "SYN-30-S" and "syn_30_s" name the same test set: lower-cased, '-' -> '_'
        return self.root / "testsets" / check_slug(name.lower().replace("-", "_"), "test-set name")

    def report_dir(self, stage: str, name: str) -> Path:
        return self.root / "reports" / stage / name

    @property
    def world_dir(self) -> Path:
        return self.root / "world"

    def demos_dir(self, task: str) -> Path:
        return self.root / "demos" / task

    def policy_dir(self, task: str, policy: str) -> Path:
        return self.root / "policies" / task / policy

    def rollout_dir(self, task: str, policy: str, setting: str) -> Path:
        return self.root / "rollouts" / task / policy / setting

    # -- FO cards -------------------------------------------------------------------------
    def card_path(self, fo_id: str) -> Path:
        return self.fo_dir(fo_id) / "fo.json"

    def fo_ids(self) -> list[str]:
        if not self.fos_dir.is_dir():
            return []
        return sorted(p.parent.name for p in self.fos_dir.glob("*/fo.json"))

    def load_card(self, fo_id: str) -> FOCard:
        path = self.card_path(fo_id)
        if not path.exists():
            known = ", ".join(self.fo_ids()) or "none"
            raise FomtoolError(f"unknown FO {fo_id!r} in {self.root} (known: {known})")
        card = FOCard.from_dict(read_json(path, "FO card"), str(path))
        if card.id != fo_id:
            raise FomtoolError(f"malformed FO card {path}: id {card.id!r} != folder {fo_id!r}")
        return card

    def cards(self) -> list[FOCard]:
        return [self.load_card(i) for i in self.fo_ids()]

    def save_card(self, card: FOCard) -> Path:
        check_slug(card.id)
        card.updated = now_iso()
        return atomic_write_json(self.card_path(card.id), card.to_dict())

    def upsert_card(
        self,
        fo_id: str,
        phrase: str | None = None,
        category: str | None = None,
        similar_group: str | None = None,
        notes: str | None = None,
    ) -> FOCard:
        """Create the card, or update the fields given. A new card needs phrase and category."""
        check_slug(fo_id)
        if self.card_path(fo_id).exists():
            card = self.load_card(fo_id)
        else:
            if not phrase or not category:
                raise FomtoolError(
                    f"FO {fo_id!r} is new: give --phrase and --category to create its card"
                )
            card = FOCard(id=fo_id, phrase=phrase, category=category)
        if phrase:
            card.phrase = phrase
        if category:
            card.category = category
        if similar_group is not None:
            card.similar_group = check_slug(similar_group, "similar group") or None
        if notes is not None:
            card.notes = notes
        self.save_card(card)
        return card

    def similar_group_members(self, fo_id: str) -> list[str]:
        """Ids of the other FOs in `fo_id`'s similar group (its hard negatives)."""
        group = self.load_card(fo_id).similar_group
        if not group:
            return []
        return [c.id for c in self.cards() if c.similar_group == group and c.id != fo_id]
