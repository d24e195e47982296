"""Visual meshes with texture coordinates (labels that wrap cans and cups), as MuJoCo .msh bytes.

Every mesh has its origin at the object's bottom centre, z up, so an object stands upright on
the table at z = 0. v = 0 is the top row of the texture PNG (MuJoCo's convention); the seam
column is duplicated so u runs 0 -> 1 around. Meshes are visual only: the world collides with
primitives (see world.py).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np


@dataclass
class Mesh:
    vertices: np.ndarray  # (n, 3) float32
    normals: np.ndarray  # (n, 3) float32
    texcoords: np.ndarray | None  # (n, 2) float32 or None
    faces: np.ndarray  # (m, 3) int32, counter-clockwise seen from outside

    def msh_bytes(self) -> bytes:
        """MuJoCo's binary .msh: 4 int32 counts, then positions, normals, texcoords, faces."""
        v = self.vertices.astype(np.float32)
        n = self.normals.astype(np.float32)
        t = self.texcoords.astype(np.float32) if self.texcoords is not None else np.zeros((0, 2))
        f = self.faces.astype(np.int32)
        head = struct.pack("4i", len(v), len(n), len(t), len(f))
        return head + v.tobytes() + n.tobytes() + t.astype(np.float32).tobytes() + f.tobytes()


def _orient(v: np.ndarray, faces: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """Drop degenerate triangles; flip those whose winding disagrees with the vertex normals."""
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    geo = np.cross(b - a, c - a)
    area = np.linalg.norm(geo, axis=1)
    faces = faces[area > 1e-12]
    geo = geo[area > 1e-12]
    want = normals[faces].sum(1)
    flip = (geo * want).sum(1) < 0
    faces[flip] = faces[flip][:, ::-1]
    return faces.astype(np.int32)


Segment = tuple[tuple[float, float, float], tuple[float, float, float]]


def lathe(segments: list[Segment], n: int = 32) -> Mesh:
    """Revolve profile segments ((r, z, v), (r, z, v)) about z. Each segment gets its own
    vertex rings (sharp edges, its own v range); its normal points where (dz, -dr) points."""
    ang = np.linspace(0, 2 * np.pi, n + 1)
    cos, sin = np.cos(ang), np.sin(ang)
    verts, norms, uvs, faces = [], [], [], []
    for (r0, z0, v0), (r1, z1, v1) in segments:
        nr, nz = z1 - z0, -(r1 - r0)
        ln = np.hypot(nr, nz)
        nr, nz = nr / ln, nz / ln
        base = sum(len(x) for x in verts)
        for r, z, vv in ((r0, z0, v0), (r1, z1, v1)):
            verts.append(np.stack([r * cos, r * sin, np.full(n + 1, z)], 1))
            norms.append(np.stack([nr * cos, nr * sin, np.full(n + 1, nz)], 1))
            uvs.append(np.stack([ang / (2 * np.pi), np.full(n + 1, vv)], 1))
        i = np.arange(n)
        a, b = base + i, base + n + 1 + i
        faces.append(np.concatenate([np.stack([a, b, b + 1], 1), np.stack([a, b + 1, a + 1], 1)]))
    v, nn = np.concatenate(verts), np.concatenate(norms)
    return Mesh(v, nn, np.concatenate(uvs), _orient(v, np.concatenate(faces), nn))


def can_side(radius: float, height: float, n: int = 32) -> Mesh:
    """The label: an open tube, u around (seam at +x), v = 0 at the top rim."""
    return lathe([((radius, 0.0, 1.0), (radius, height, 0.0))], n)


def cup_shell(
    r_top: float,
    r_bottom: float,
    height: float,
    wall: float = 0.003,
    label_v: float = 0.8,
    n: int = 32,
) -> Mesh:
    """Outer wall carries the label (v 0 at the rim .. label_v at the foot); rim, inner wall
    and both bottoms sample the plain interior strip below it."""
    iv = (label_v + 1.0) / 2
    floor = max(wall, 0.006)
    return lathe(
        [
            ((0.0, 0.0, iv), (r_bottom, 0.0, iv)),
            ((r_bottom, 0.0, label_v), (r_top, height, 0.0)),
            ((r_top, height, iv), (r_top - wall, height, iv)),
            ((r_top - wall, height, iv), (r_bottom - wall, floor, iv)),
            ((r_bottom - wall, floor, iv), (0.0, floor, iv)),
        ],
        n,
    )


def cup_handle(
    r_top: float, r_bottom: float, height: float, thickness: float = 0.0045, n: int = 16, k: int = 8
) -> Mesh:
    """A C-shaped tube on the +x side, its ends sunk into the wall."""
    z1, z2 = 0.78 * height, 0.28 * height
    zc, rad = (z1 + z2) / 2, (z1 - z2) / 2
    th = np.linspace(-np.pi / 2, np.pi / 2, n)
    wall_x = r_bottom + (r_top - r_bottom) * (zc + rad * np.sin(th)) / height
    centre = np.stack(
        [wall_x - 0.002 + 0.85 * rad * np.cos(th), np.zeros(n), zc + rad * np.sin(th)], 1
    )
    tangent = np.gradient(centre, axis=0)
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    side = np.array([0.0, 1.0, 0.0])
    phi = np.linspace(0, 2 * np.pi, k, endpoint=False)
    verts, norms = [], []
    for c, t in zip(centre, tangent, strict=True):
        b = np.cross(t, side)
        for p in phi:
            d = np.cos(p) * side + np.sin(p) * b
            verts.append(c + thickness * d)
            norms.append(d)
    faces = []
    for i in range(n - 1):
        for j in range(k):
            a, b = i * k + j, i * k + (j + 1) % k
            faces += [[a, a + k, b + k], [a, b + k, b]]
    v, nn = np.array(verts), np.array(norms)
    return Mesh(v, nn, None, _orient(v, np.array(faces), nn))


def disc(radius: float, n: int = 32) -> Mesh:
    """A flat disc at z = 0 facing +z; planar texture coordinates (the texture's top = +y)."""
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    xy = np.concatenate([[[0.0, 0.0]], np.stack([np.cos(ang), np.sin(ang)], 1) * radius])
    v = np.concatenate([xy, np.zeros((n + 1, 1))], 1)
    uv = np.stack([0.5 + 0.5 * xy[:, 0] / radius, 0.5 - 0.5 * xy[:, 1] / radius], 1)
    nn = np.tile([0.0, 0.0, 1.0], (n + 1, 1))
    i = np.arange(n)
    faces = np.stack([np.zeros(n, int), 1 + i, 1 + (i + 1) % n], 1)
    return Mesh(v, nn, uv, _orient(v, faces, nn))


# (normal, right, up, atlas column, atlas row): each face upright seen from outside.
_BOX_FACES = (
    ((1, 0, 0), (0, 1, 0), (0, 0, 1), 0, 0),
    ((-1, 0, 0), (0, -1, 0), (0, 0, 1), 1, 0),
    ((0, 1, 0), (-1, 0, 0), (0, 0, 1), 2, 0),
    ((0, -1, 0), (1, 0, 0), (0, 0, 1), 0, 1),
    ((0, 0, 1), (0, -1, 0), (1, 0, 0), 1, 1),
    ((0, 0, -1), (0, 1, 0), (1, 0, 0), 2, 1),
)


def box(sx: float, sy: float, sz: float) -> Mesh:
    """A 24-vertex box (full sizes sx, sy, sz; bottom at z = 0) on a 3x2 texture atlas:
    row 0 = +X, -X, +Y; row 1 = -Y, +Z, -Z (see textures.box_atlas)."""
    half = np.array([sx, sy, sz]) / 2
    centre = np.array([0.0, 0.0, sz / 2])
    verts, norms, uvs, faces = [], [], [], []
    for normal, right, up, col, row in _BOX_FACES:
        nrm, rt, upv = (np.array(a, float) for a in (normal, right, up))
        base = len(verts)
        for sr, su in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
            verts.append(centre + half * nrm + sr * half * rt + su * half * upv)
            norms.append(nrm)
            uvs.append([(col + (sr + 1) / 2) / 3, (row + (1 - su) / 2) / 2])
        faces += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
    v, nn = np.array(verts), np.array(norms)
    return Mesh(v, nn, np.array(uvs), _orient(v, np.array(faces), nn))
