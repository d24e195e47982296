"""The simulated lab's world: 30 fine-grained objects (FOs) in similar groups, passive task
objects, distractors, a table, lights and the static camera, as one MuJoCo scene.

`generate_world(seed)` is pure and deterministic; `build_model(spec)` compiles it in memory
(no disk: the MJCF string plus an assets dict of PNG textures and .msh meshes);
`write_world(ws, spec)` writes the same files to `world/` and the FO cards to `fos/`;
`load_world(ws)` reads them back. Seed 0 is the documented SYN-30 world.

Frames: the table top is z = 0, the arm's base sits at the origin reaching along +x, objects
are placed in x 0.18..0.50 m, y -0.25..0.25 m. Every object body has its origin at its bottom
centre and a free joint; an object not in the scene is parked 20+ m away on the floor, beyond
the cameras' far clipping plane (never rendered, never in a mask).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from fomtool.data.images import encode_image
from fomtool.errors import FomtoolError
from fomtool.sim import meshes, textures
from fomtool.sim.textures import COLOURS, FAMILIES
from fomtool.workspace import Workspace, atomic_dir, atomic_write_json, read_json

SYN30_SEED = 0
FO_CATEGORIES = ("can", "cup", "lid", "box")
DISTRACTOR_CATEGORIES = ("bottle", "apple", "lemon", "block")
PASSIVE_CATEGORIES = ("basket", "pad", "coaster")
# Every word an FO phrase uses: a colour word + a category noun, never a word that names
# label artwork (a pretraining recipe with pattern prompts adds artwork adjectives to the
# segmenter's tokenizer, but FO phrases and so the text prompts stay without them).
CONCEPT_VOCABULARY: tuple[str, ...] = (
    tuple(COLOURS) + FO_CATEGORIES + DISTRACTOR_CATEGORIES + PASSIVE_CATEGORIES
)
SYN30_COUNTS = {"can": 9, "cup": 7, "lid": 6, "box": 8}
N_FOS = 30
TABLE_Z = 0.0
FLOOR_Z = -0.75
PARK_X = 20.0  # parked objects live at x >= PARK_X, beyond zfar (10 m)
STATIC_CAMERA = {"pos": (0.90, 0.34, 0.46), "target": (0.33, 0.0, 0.0), "fovy": 60.0}
WORKSPACE_X = (0.18, 0.50)
WORKSPACE_Y = (-0.25, 0.25)

# Texture canvas sizes (w, h)
CAN_TEX = (256, 128)
CUP_TEX = (256, 160)  # 128 label rows + 32 interior rows: label_v = 0.8
LID_TEX = (128, 128)
BOX_FACE = 96


@dataclass
class ObjectSpec:
    """One object of the world. FOs carry label artwork (`pattern` family + `params`); group
    mates share category, colour, accent, `size` (the silhouette) and phrase."""

    id: str
    kind: str  # "fo" | "passive" | "distractor"
    category: str
    colour: str
    phrase: str
    rgb: list[int]
    size: dict[str, float]
    mass: float
    similar_group: str | None = None
    accent: list[int] | None = None
    pattern: str | None = None
    params: dict[str, Any] = field(default_factory=dict)
    difficulty: str | None = None  # "easy": mates use different families; "hard": one family
    trim: bool = False
    tex_seed: int = 0

    @property
    def body(self) -> str:
        return f"{self.kind}/{self.id}"

    @property
    def footprint(self) -> float:
        """Radius (m) of a circle that holds the object's outline seen from above."""
        s = self.size
        if self.category in ("can", "bottle", "lid", "coaster"):
            return s["radius"]
        if self.category == "cup":
            return s["r_top"] + 0.45 * s["height"] * 0.5 + 0.006
        if self.category in ("box", "basket", "pad"):
            return float(np.hypot(s["sx"], s["sy"]) / 2)
        if self.category == "apple":
            return s["radius"]
        if self.category == "lemon":
            return s["radius"] * 1.3
        if self.category == "block":
            return s["edge"] * 0.71
        raise ValueError(self.category)

    @property
    def height(self) -> float:
        s = self.size
        if "height" in s:
            return s["height"]
        if "sz" in s:
            return s["sz"]
        if "edge" in s:
            return s["edge"]
        return 2 * s["radius"]


@dataclass
class WorldSpec:
    seed: int
    objects: list[ObjectSpec]

    @property
    def fos(self) -> list[ObjectSpec]:
        return [o for o in self.objects if o.kind == "fo"]

    @property
    def distractors(self) -> list[ObjectSpec]:
        return [o for o in self.objects if o.kind == "distractor"]

    @property
    def passives(self) -> list[ObjectSpec]:
        return [o for o in self.objects if o.kind == "passive"]

    def get(self, obj_id: str) -> ObjectSpec:
        for o in self.objects:
            if o.id == obj_id:
                return o
        raise FomtoolError(
            f"no object {obj_id!r} in the simulated world (seed {self.seed}); "
            "see `fomtool sim world` and world/world.json"
        )

    def groups(self) -> dict[str, list[ObjectSpec]]:
        out: dict[str, list[ObjectSpec]] = {}
        for o in self.fos:
            out.setdefault(o.similar_group or o.id, []).append(o)
        return out

    def mates(self, fo_id: str) -> list[ObjectSpec]:
        g = self.get(fo_id).similar_group
        return [o for o in self.fos if o.similar_group == g and o.id != fo_id]

    def to_dict(self) -> dict[str, Any]:
        return {"seed": self.seed, "objects": [asdict(o) for o in self.objects]}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> WorldSpec:
        try:
            return cls(int(d["seed"]), [ObjectSpec(**o) for o in d["objects"]])
        except (KeyError, TypeError, ValueError) as e:
            raise FomtoolError(
                f"malformed world.json ({e}); rebuild with `fomtool sim world`"
            ) from None


# ---------------------------------------------------------------------------------------------
# Generating a world (pure: seed -> spec)


def _partition(n: int, rng: np.random.Generator) -> list[int]:
    """Split n into similar groups of 2-4 members."""
    sizes = []
    while n > 0:
        options = [s for s in (2, 3, 4) if n - s == 0 or n - s >= 2]
        s = int(rng.choice(options))
        sizes.append(s)
        n -= s
    return sizes


def _category_counts(seed: int, rng: np.random.Generator) -> dict[str, int]:
    if seed == SYN30_SEED:
        return dict(SYN30_COUNTS)
    extra = rng.multinomial(N_FOS - 4 * 5, [0.25] * 4)
    return {c: 5 + int(e) for c, e in zip(FO_CATEGORIES, extra, strict=True)}


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return round(float(rng.uniform(lo, hi)), 4)


def _fo_size(category: str, rng: np.random.Generator) -> tuple[dict[str, float], float]:
    """Silhouette (m) and mass (kg). Cans, cups and lids stay under 64 mm across so the
    70 mm gripper closes on them; lids are wider than every cup mouth."""
    if category == "can":
        return {"radius": _u(rng, 0.025, 0.029), "height": _u(rng, 0.095, 0.125)}, _u(
            rng, 0.12, 0.2
        )
    if category == "cup":
        r_top = _u(rng, 0.025, 0.029)
        size = {"r_top": r_top, "r_bottom": round(r_top * _u(rng, 0.78, 0.92), 4)}
        size["height"] = _u(rng, 0.07, 0.095)
        return size, _u(rng, 0.08, 0.14)
    if category == "lid":
        return {"radius": _u(rng, 0.030, 0.032), "height": _u(rng, 0.012, 0.018)}, _u(
            rng, 0.02, 0.04
        )
    if category == "box":
        size = {"sx": _u(rng, 0.045, 0.065), "sy": _u(rng, 0.040, 0.058)}
        size["sz"] = _u(rng, 0.06, 0.10)
        return size, _u(rng, 0.06, 0.15)
    raise ValueError(category)


def _member_patterns(
    n: int, difficulty: str, rng: np.random.Generator
) -> list[tuple[str, dict[str, Any]]]:
    """Artwork of n group mates: "easy" = n different families, "hard" = one family with
    parameters that differ in signature (stripe count, band layout, logo shape...)."""
    if difficulty == "easy":
        fams = [str(f) for f in rng.choice(FAMILIES, size=n, replace=False)]
        return [(f, textures.random_params(f, rng)) for f in fams]
    fam = str(rng.choice(FAMILIES))
    out: list[tuple[str, dict[str, Any]]] = []
    seen: set[tuple] = set()
    while len(out) < n:
        p = textures.random_params(fam, rng)
        sig = textures.signature(fam, p)
        if sig not in seen:
            seen.add(sig)
            out.append((fam, p))
    return out


def _distractor_size(category: str, rng: np.random.Generator) -> tuple[dict[str, float], float]:
    if category == "bottle":
        return {"radius": _u(rng, 0.027, 0.032), "height": _u(rng, 0.15, 0.2)}, 0.2
    if category == "apple":
        return {"radius": _u(rng, 0.032, 0.04)}, 0.15
    if category == "lemon":
        return {"radius": _u(rng, 0.024, 0.028)}, 0.1
    if category == "block":
        return {"edge": _u(rng, 0.03, 0.045)}, 0.05
    raise ValueError(category)


DISTRACTOR_COLOURS = {
    "bottle": ("green", "blue", "white", "brown", "cyan"),
    "apple": ("red", "green"),
    "lemon": ("yellow",),
    "block": ("red", "blue", "yellow", "green", "orange", "purple"),
}
DISTRACTOR_COUNTS = {"bottle": 3, "apple": 2, "lemon": 2, "block": 4}


def generate_world(seed: int = SYN30_SEED) -> WorldSpec:
    """The world of `seed`: 30 FOs in similar groups of 2-4 (shared category, colour, phrase,
    silhouette; label artwork differs), 3 passive objects and 11 distractors."""
    rng = np.random.default_rng([seed, 0x5EED])
    objects: list[ObjectSpec] = []
    counts = _category_counts(seed, rng)
    for category in FO_CATEGORIES:
        sizes = _partition(counts[category], rng)
        colours = [str(c) for c in rng.choice(list(COLOURS), size=len(sizes), replace=False)]
        difficulties = (["easy", "hard"] * len(sizes))[: len(sizes)]
        rng.shuffle(difficulties)
        for n, colour, difficulty in zip(sizes, colours, difficulties, strict=True):
            group = f"{colour}_{category}"
            size, mass = _fo_size(category, rng)
            rgb = list(textures.jitter_colour(colour, rng))
            accent = list(textures.accent_for(colour, rng))
            trim = bool(rng.integers(2))
            for k, (fam, params) in enumerate(_member_patterns(n, difficulty, rng), start=1):
                objects.append(
                    ObjectSpec(
                        id=f"{group}_{k}",
                        kind="fo",
                        category=category,
                        colour=colour,
                        phrase=f"{colour} {category}",
                        rgb=rgb,
                        size=dict(size),
                        mass=mass,
                        similar_group=group,
                        accent=accent,
                        pattern=fam,
                        params=params,
                        difficulty=difficulty,
                        trim=trim,
                        tex_seed=int(rng.integers(1 << 30)),
                    )
                )
    basket_colour = str(rng.choice(["brown", "grey", "blue"]))
    passives = [
        ("basket", "basket", basket_colour, {"sx": 0.17, "sy": 0.13, "sz": 0.065, "wall": 0.005}),
        ("goal_pad", "pad", "green", {"sx": 0.10, "sy": 0.10, "sz": 0.003}),
        ("coaster", "coaster", "brown", {"radius": 0.045, "height": 0.005}),
    ]
    for pid, cat, colour, size in passives:
        objects.append(
            ObjectSpec(
                pid,
                "passive",
                cat,
                colour,
                f"{colour} {cat}",
                list(textures.jitter_colour(colour, rng, 6)),
                size,
                0.3,
            )
        )
    for cat, n in DISTRACTOR_COUNTS.items():
        for k in range(1, n + 1):
            colour = str(rng.choice(DISTRACTOR_COLOURS[cat]))
            size, mass = _distractor_size(cat, rng)
            objects.append(
                ObjectSpec(
                    f"{cat}_{k}",
                    "distractor",
                    cat,
                    colour,
                    f"{colour} {cat}",
                    list(textures.jitter_colour(colour, rng)),
                    size,
                    mass,
                )
            )
    return WorldSpec(seed, objects)


# ---------------------------------------------------------------------------------------------
# Textures and meshes of a spec


def _fo_texture(o: ObjectSpec) -> np.ndarray:
    base, accent = tuple(o.rgb), tuple(o.accent or o.rgb)
    if o.category == "can":
        return textures.draw_label(
            *CAN_TEX, base, accent, o.pattern, o.params, 3, o.trim, o.tex_seed
        )
    if o.category == "cup":
        w, h = CUP_TEX
        label = textures.draw_label(
            w, 128, base, accent, o.pattern, o.params, 2, o.trim, o.tex_seed
        )
        inside = textures.plain(w, h - 128, tuple(int(c * 0.8) for c in base), o.tex_seed + 1)
        return np.concatenate([label, inside], 0)
    if o.category == "lid":
        return textures.draw_label(
            *LID_TEX, base, accent, o.pattern, o.params, 1, o.trim, o.tex_seed
        )
    if o.category == "box":
        return textures.box_atlas(BOX_FACE, base, accent, o.pattern, o.params, o.trim, o.tex_seed)
    raise ValueError(o.category)


def _group_meshes(o: ObjectSpec) -> dict[str, meshes.Mesh]:
    """Meshes of a FO's silhouette, shared by its whole group (file stem -> mesh)."""
    s, g = o.size, o.similar_group
    if o.category == "can":
        return {f"{g}_label": meshes.can_side(s["radius"], s["height"])}
    if o.category == "cup":
        return {
            f"{g}_shell": meshes.cup_shell(s["r_top"], s["r_bottom"], s["height"]),
            f"{g}_handle": meshes.cup_handle(s["r_top"], s["r_bottom"], s["height"]),
        }
    if o.category == "lid":
        return {f"{g}_top": meshes.disc(s["radius"] * 0.985)}
    if o.category == "box":
        return {f"{g}_box": meshes.box(s["sx"], s["sy"], s["sz"])}
    raise ValueError(o.category)


def _table_texture() -> np.ndarray:
    """Light wood: streaks along x, a little grain noise."""
    rng = np.random.default_rng(7)
    h, w = 512, 512
    streak = np.cumsum(rng.normal(0, 1, h)) * 0.8
    streak = (streak - streak.mean())[:, None] + rng.normal(0, 2.5, (h, w))
    base = np.array([196, 164, 122], np.float32)
    img = base + streak[..., None] * np.array([1.0, 0.85, 0.6])
    return np.clip(img, 0, 255).astype(np.uint8)


def world_assets(spec: WorldSpec) -> dict[str, bytes]:
    """Every file the scene XML references, keyed by its path relative to world/."""
    assets: dict[str, bytes] = {"textures/table.png": encode_image(_table_texture(), ".png")}
    for o in spec.fos:
        assets[f"textures/{o.id}.png"] = encode_image(_fo_texture(o), ".png")
        for stem, mesh in _group_meshes(o).items():
            key = f"meshes/{stem}.msh"
            if key not in assets:
                assets[key] = mesh.msh_bytes()
    return assets


# ---------------------------------------------------------------------------------------------
# MJCF


def _f(*v: float) -> str:
    return " ".join(f"{x:.5g}" for x in v)


def _rgba(rgb: list[int] | tuple, a: float = 1.0) -> str:
    return _f(*(c / 255 for c in rgb), a)


def look_at(pos: tuple, target: tuple) -> str:
    """MJCF `xyaxes` of a camera at pos looking at target (z up)."""
    p, t = np.asarray(pos, float), np.asarray(target, float)
    fwd = (t - p) / np.linalg.norm(t - p)
    right = np.cross(fwd, [0, 0, 1])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    return _f(*right, *up)


def _fo_assets_xml(o: ObjectSpec) -> str:
    xml = [
        f'<texture name="tex/{o.id}" type="2d" file="{o.id}.png"/>',
        f'<material name="mat/{o.id}" texture="tex/{o.id}" specular="0.3" shininess="0.4"/>',
        f'<material name="mat/{o.id}/plain" rgba="{_rgba(o.rgb)}" specular="0.3" shininess="0.4"/>',
    ]
    return "\n".join(xml)


def _group_assets_xml(o: ObjectSpec) -> str:
    return "\n".join(
        f'<mesh name="mesh/{stem}" file="{stem}.msh" inertia="shell"/>' for stem in _group_meshes(o)
    )


def _fo_geoms(o: ObjectSpec) -> list[str]:
    s, g, m = o.size, o.similar_group, f"mat/{o.id}"
    if o.category == "can":
        r, h = s["radius"], s["height"]
        return [
            f'<geom class="visual" type="mesh" mesh="mesh/{g}_label" material="{m}"/>',
            # the caps: a metal cylinder just inside the label tube
            f'<geom class="visual" type="cylinder" size="{_f(r - 0.0004, h / 2)}" '
            f'pos="{_f(0, 0, h / 2)}" material="metal"/>',
            f'<geom class="collision" type="cylinder" size="{_f(r, h / 2)}" '
            f'pos="{_f(0, 0, h / 2)}" mass="{o.mass}"/>',
        ]
    if o.category == "cup":
        rt, rb, h = s["r_top"], s["r_bottom"], s["height"]
        hz = 0.25 * h
        return [
            f'<geom class="visual" type="mesh" mesh="mesh/{g}_shell" material="{m}"/>',
            f'<geom class="visual" type="mesh" mesh="mesh/{g}_handle" material="{m}/plain"/>',
            f'<geom class="collision" type="cylinder" size="{_f((rt + rb) / 2, h / 2)}" '
            f'pos="{_f(0, 0, h / 2)}" mass="{o.mass}"/>',
            f'<geom class="collision" type="box" size="{_f(hz * 0.5, 0.005, hz)}" '
            f'pos="{_f(rt + hz * 0.4, 0, 0.53 * h)}" mass="0.005"/>',
        ]
    if o.category == "lid":
        r, h = s["radius"], s["height"]
        return [
            f'<geom class="visual" type="cylinder" size="{_f(r, h / 2)}" pos="{_f(0, 0, h / 2)}" '
            f'material="{m}/plain"/>',
            f'<geom class="visual" type="mesh" mesh="mesh/{g}_top" pos="{_f(0, 0, h + 0.0004)}" '
            f'material="{m}"/>',
            f'<geom class="collision" type="cylinder" size="{_f(r, h / 2)}" '
            f'pos="{_f(0, 0, h / 2)}" mass="{o.mass}"/>',
        ]
    if o.category == "box":
        sx, sy, sz = s["sx"], s["sy"], s["sz"]
        return [
            f'<geom class="visual" type="mesh" mesh="mesh/{g}_box" material="{m}"/>',
            f'<geom class="collision" type="box" size="{_f(sx / 2, sy / 2, sz / 2)}" '
            f'pos="{_f(0, 0, sz / 2)}" mass="{o.mass}"/>',
        ]
    raise ValueError(o.category)


def _prim_geoms(o: ObjectSpec) -> list[str]:
    """Distractors and passive objects: plain primitives that both show and collide."""
    s, m = o.size, f"mat/{o.id}"
    g = f'class="prim" material="{m}"'
    if o.category == "bottle":
        r, h = s["radius"], s["height"]
        body = 0.62 * h
        return [
            f'<geom {g} type="cylinder" size="{_f(r, body / 2)}" pos="{_f(0, 0, body / 2)}" '
            f'mass="{o.mass}"/>',
            f'<geom {g} type="ellipsoid" size="{_f(r, r, 0.14 * h)}" pos="{_f(0, 0, body)}" '
            'mass="0.01"/>',
            f'<geom {g} type="cylinder" size="{_f(0.38 * r, 0.12 * h)}" pos="{_f(0, 0, 0.84 * h)}" '
            'mass="0.005"/>',
            f'<geom class="prim" material="cap" type="cylinder" size="{_f(0.42 * r, 0.04 * h)}" '
            f'pos="{_f(0, 0, 0.96 * h)}" mass="0.003"/>',
        ]
    if o.category == "apple":
        r = s["radius"]
        return [
            f'<geom {g} type="ellipsoid" size="{_f(r, r, 0.88 * r)}" pos="{_f(0, 0, 0.88 * r)}" '
            f'mass="{o.mass}"/>',
            f'<geom class="prim" material="stem" type="capsule" size="0.0025 0.007" '
            f'pos="{_f(0, 0, 1.78 * r)}" mass="0.001"/>',
        ]
    if o.category == "lemon":
        r = s["radius"]
        return [
            f'<geom {g} type="ellipsoid" size="{_f(1.3 * r, r, r)}" pos="{_f(0, 0, r)}" '
            f'mass="{o.mass}"/>'
        ]
    if o.category == "block":
        e = s["edge"]
        return [
            f'<geom {g} type="box" size="{_f(e / 2, e / 2, e / 2)}" pos="{_f(0, 0, e / 2)}" '
            f'mass="{o.mass}"/>'
        ]
    if o.category == "basket":
        sx, sy, sz, t = s["sx"], s["sy"], s["sz"], s["wall"]
        walls = [
            (0, 0, t / 2, sx / 2, sy / 2, t / 2),
            (sx / 2 - t / 2, 0, sz / 2, t / 2, sy / 2, sz / 2),
            (-sx / 2 + t / 2, 0, sz / 2, t / 2, sy / 2, sz / 2),
            (0, sy / 2 - t / 2, sz / 2, sx / 2, t / 2, sz / 2),
            (0, -sy / 2 + t / 2, sz / 2, sx / 2, t / 2, sz / 2),
        ]
        return [
            f'<geom {g} type="box" size="{_f(hx, hy, hz)}" pos="{_f(x, y, z)}" mass="0.08"/>'
            for x, y, z, hx, hy, hz in walls
        ]
    if o.category == "pad":
        sx, sy, sz = s["sx"], s["sy"], s["sz"]
        return [
            f'<geom {g} type="box" size="{_f(sx / 2, sy / 2, sz / 2)}" pos="{_f(0, 0, sz / 2)}" '
            'mass="0.05"/>'
        ]
    if o.category == "coaster":
        r, h = s["radius"], s["height"]
        return [
            f'<geom {g} type="cylinder" size="{_f(r, h / 2)}" pos="{_f(0, 0, h / 2)}" mass="0.02"/>'
        ]
    raise ValueError(o.category)


def park_position(index: int) -> tuple[float, float, float]:
    """Where object number `index` waits when it is not in the scene (out of every view)."""
    return (PARK_X + 0.3 * (index % 20), 0.3 * (index // 20), FLOOR_Z)


def object_body_xml(o: ObjectSpec, pos: tuple[float, float, float]) -> str:
    geoms = _fo_geoms(o) if o.kind == "fo" else _prim_geoms(o)
    inner = "\n  ".join([f'<freejoint name="{o.body}/joint"/>', *geoms])
    return f'<body name="{o.body}" pos="{_f(*pos)}">\n  {inner}\n</body>'


def object_assets_xml(spec: WorldSpec, objects: list[ObjectSpec]) -> str:
    out, groups = [], set()
    for o in objects:
        if o.kind == "fo":
            out.append(_fo_assets_xml(o))
            if o.similar_group not in groups:
                groups.add(o.similar_group)
                out.append(_group_assets_xml(o))
        else:
            out.append(f'<material name="mat/{o.id}" rgba="{_rgba(o.rgb)}" specular="0.2"/>')
    return "\n".join(out)


COMMON_ASSETS = """
<material name="metal" rgba="0.6 0.6 0.62 1" specular="0.3" shininess="0.5"/>
<material name="cap" rgba="0.9 0.9 0.9 1" specular="0.3"/>
<material name="stem" rgba="0.35 0.22 0.1 1"/>
"""

DEFAULTS = """
<default class="visual"><geom contype="0" conaffinity="0" group="1" density="0"/></default>
<default class="collision"><geom group="3" solref="0.008 1" friction="1 0.01 0.001"/></default>
<default class="prim"><geom group="1" solref="0.008 1" friction="1 0.01 0.001"/></default>
"""


def arm_fragments() -> dict[str, str]:
    """The arm's MJCF sections from fomtool.sim.arm, or {} while that module does not exist."""
    try:
        from fomtool.sim import arm
    except ImportError:
        return {}
    return arm.arm_fragments()


VISUAL_XML = (
    '<visual><global offwidth="640" offheight="640"/><map znear="0.01" zfar="10"/>'
    '<quality shadowsize="1024"/>'
    '<headlight ambient="0.32 0.32 0.32" diffuse="0.35 0.35 0.35" specular="0.05 0.05 0.05"/>'
    "</visual>"
)
OPTION_XML = '<option timestep="0.002" cone="elliptic" impratio="10"/>'


STATISTIC_XML = '<statistic center="0.3 0 0.1" extent="1"/>'


def compose_scene(
    sections: list[dict[str, str]],
    model: str = "fomtool-lab",
    statistic: str = STATISTIC_XML,
    visual: str = VISUAL_XML,
) -> str:
    """One MJCF document from section fragments: "default", "asset", "worldbody", "contact",
    "equality", "actuator", "sensor" hold inner XML (empty ones are left out); an "option"
    element given by a fragment (the arm's grasping contact settings) replaces ours."""
    keys = ("default", "asset", "worldbody", "contact", "equality", "actuator", "sensor")
    body = []
    for k in keys:
        text = "\n".join(s.get(k, "") for s in sections if s.get(k, "").strip())
        if text:
            body.append(f"<{k}>\n{text}\n</{k}>")
    option = next((s["option"] for s in sections if s.get("option")), OPTION_XML)
    return "\n".join(
        [
            f'<mujoco model="{model}">',
            '<compiler angle="radian" meshdir="meshes" texturedir="textures" autolimits="true"/>',
            option,
            statistic,
            visual,
            *body,
            "</mujoco>",
        ]
    )


def lab_sections(spec: WorldSpec) -> dict[str, str]:
    """The lab without the arm: floor, table, lights, the static camera and every object."""
    cam = STATIC_CAMERA
    world = [
        '<geom name="floor" type="plane" size="3 3 0.1" pos="0 0 -0.75" material="floor"/>',
        '<geom name="table" type="box" size="0.5 0.6 0.02" pos="0.3 0 -0.02" material="table"/>',
        *(
            f'<geom name="table_leg{i}" type="box" size="0.025 0.025 0.355" '
            f'pos="{_f(x, y, -0.395)}" material="leg"/>'
            for i, (x, y) in enumerate([(-0.15, -0.55), (-0.15, 0.55), (0.75, -0.55), (0.75, 0.55)])
        ),
        '<light name="key" directional="true" pos="0.6 0.5 1.6" dir="-0.25 -0.3 -1" '
        'diffuse="0.55 0.55 0.55" specular="0.2 0.2 0.2" castshadow="false"/>',
        '<light name="fill" directional="true" pos="-0.4 -0.6 1.2" dir="0.4 0.5 -1" '
        'diffuse="0.2 0.2 0.22" specular="0 0 0" castshadow="false"/>',
        f'<camera name="static" pos="{_f(*cam["pos"])}" '
        f'xyaxes="{look_at(cam["pos"], cam["target"])}" fovy="{cam["fovy"]}"/>',
    ]
    world += [object_body_xml(o, park_position(i)) for i, o in enumerate(spec.objects)]
    assets = [
        '<texture name="sky" type="skybox" builtin="gradient" rgb1="0.78 0.8 0.83" '
        'rgb2="0.45 0.47 0.5" width="64" height="64"/>',
        '<texture name="floor" type="2d" builtin="checker" rgb1="0.42 0.42 0.44" '
        'rgb2="0.36 0.36 0.38" width="256" height="256"/>',
        '<material name="floor" texture="floor" texrepeat="12 12"/>',
        '<texture name="table" type="2d" file="table.png"/>',
        '<material name="table" texture="table" specular="0.1"/>',
        '<material name="leg" rgba="0.3 0.3 0.32 1"/>',
        COMMON_ASSETS,
        object_assets_xml(spec, spec.objects),
    ]
    return {"default": DEFAULTS, "asset": "\n".join(assets), "worldbody": "\n".join(world)}


def scene_xml(spec: WorldSpec, with_arm: bool = True) -> str:
    """The scene MJCF: the lab plus, when fomtool.sim.arm exists and with_arm, the arm."""
    sections = [lab_sections(spec)]
    if with_arm:
        arm = arm_fragments()
        if arm:
            sections.append(arm)
    return compose_scene(sections)


def build_model(spec: WorldSpec, with_arm: bool = True):
    """Compile the world in memory (no files): mujoco.MjModel."""
    import mujoco

    try:
        return mujoco.MjModel.from_xml_string(scene_xml(spec, with_arm), assets=world_assets(spec))
    except ValueError as e:
        raise FomtoolError(f"the simulated world does not compile: {e}") from None


# ---------------------------------------------------------------------------------------------
# The world on disk


def write_world(ws: Workspace, spec: WorldSpec, with_arm: bool = True) -> dict[str, Any]:
    """Write world/ (world.json, scene.xml, textures/, meshes/) atomically and the FO cards."""
    for o in spec.fos:  # never overwrite a card a person made for a real object
        path = ws.card_path(o.id)
        if path.exists() and "sim" not in ws.load_card(o.id).extra:
            raise FomtoolError(
                f"FO card {o.id!r} exists and is not from a simulated world; "
                "use another workspace for the simulated lab"
            )
    # Another seed reuses ids (red_can_1) for other objects: its photos would be mislabelled.
    seeds = {c.extra["sim"].get("world_seed") for c in ws.cards() if "sim" in c.extra}
    if seeds - {spec.seed}:
        raise FomtoolError(
            f"{ws.root} holds the FOs of simulated world seed {sorted(seeds)[0]}; "
            f"build the world of seed {spec.seed} in a new workspace"
        )
    xml = scene_xml(spec, with_arm)
    assets = world_assets(spec)
    import mujoco

    try:
        mujoco.MjModel.from_xml_string(xml, assets=assets)
    except ValueError as e:
        raise FomtoolError(f"the simulated world does not compile: {e}") from None
    with atomic_dir(ws.world_dir) as tmp:  # a new world: view.png is regenerated by sim view
        for rel, data in assets.items():
            (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
            (tmp / rel).write_bytes(data)
        (tmp / "scene.xml").write_text(xml, "utf-8")
        atomic_write_json(tmp / "world.json", spec.to_dict())
    kept = []
    for o in spec.fos:
        old = ws.load_card(o.id) if ws.card_path(o.id).exists() else None
        phrase = o.phrase
        if old is not None and old.extra.get("sim") and old.phrase != o.phrase:
            phrase = old.phrase  # set by the user on this card: a rerun does not revert it
            kept.append(o.id)
        card = ws.upsert_card(
            o.id, phrase=phrase, category=o.category, similar_group=o.similar_group
        )
        card.extra["sim"] = {
            "world_seed": spec.seed,
            "colour": o.colour,
            "pattern": o.pattern,
            "difficulty": o.difficulty,
        }
        if not card.notes:
            card.notes = f"simulated FO (world seed {spec.seed})"
        ws.save_card(card)
    return {
        "seed": spec.seed,
        "fos": len(spec.fos),
        "groups": len(spec.groups()),
        "passive": len(spec.passives),
        "distractors": len(spec.distractors),
        "arm": with_arm and bool(arm_fragments()),
        "phrases_kept": kept,  # cards whose phrase the user changed
        "world": str(ws.world_dir),
    }


def world_exists(ws: Workspace) -> bool:
    return (ws.world_dir / "world.json").is_file() and (ws.world_dir / "scene.xml").is_file()


def load_spec(ws: Workspace) -> WorldSpec:
    if not world_exists(ws):
        raise FomtoolError(
            f"no simulated world in {ws.root}; build one with `fomtool sim world -w {ws.root}`"
        )
    return WorldSpec.from_dict(read_json(ws.world_dir / "world.json", "world spec"))


def load_world(ws: Workspace):
    """(WorldSpec, mujoco.MjModel) of the workspace's world/."""
    import mujoco

    spec = load_spec(ws)
    try:
        model = mujoco.MjModel.from_xml_path(str(ws.world_dir / "scene.xml"))
    except ValueError as e:
        raise FomtoolError(
            f"world/scene.xml does not load ({e}); rebuild with `fomtool sim world`"
        ) from None
    return spec, model


def describe(spec: WorldSpec) -> list[dict[str, Any]]:
    """One row per similar group: what `fomtool sim world` prints and the README tabulates."""
    rows = []
    for group, members in spec.groups().items():
        m0 = members[0]
        rows.append(
            {
                "group": group,
                "phrase": m0.phrase,
                "category": m0.category,
                "difficulty": m0.difficulty,
                "members": ", ".join(o.id for o in members),
                "artwork": ", ".join(o.pattern or "" for o in members),
            }
        )
    return rows
