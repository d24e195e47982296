"""`fomtool demos show EPISODE --out PNG`: a recording at a glance, without opening any tool.
One row of evenly spaced frames per camera with the FO annotations drawn on them (the
recording's `foxglove.ImageAnnotations`, or for a recording made before them, the same
annotations rebuilt from its simulator masks or FO detections), and under them the six joint
traces and the gripper (state and action), with the shown frames marked. cv2 drawing only.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations

from fomtool.data.episodes import foxglove as fox
from fomtool.data.episodes.format import DETECTIONS_TOPIC
from fomtool.data.episodes.reader import Episode, read_episode, read_mcap
from fomtool.errors import FomtoolError

JOINT_COLORS = [(230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180),
                (70, 200, 200)]  # fmt: skip
PLOT_H = 150  # pixels of each trace panel


def _rgb(c: Any) -> tuple[int, int, int]:
    return (round(c.r * 255), round(c.g * 255), round(c.b * 255))


def draw_annotations(img: np.ndarray, ann: ImageAnnotations, scale: float = 1.0) -> np.ndarray:
    """`img` (RGB) with an ImageAnnotations message drawn as Foxglove draws it: polygons and
    boxes (LINE_LOOP), points, and the labels on a dark background; `scale` maps the
    annotation's pixels to `img`'s (a downsized tile)."""
    out = img.copy()
    for pa in ann.points:
        pts = np.array([[p.x * scale, p.y * scale] for p in pa.points], np.float32)
        if not len(pts):
            continue
        color = _rgb(pa.outline_color)
        closed = pa.type == pa.LINE_LOOP
        if closed and pa.fill_color.a > 0 and len(pts) >= 3:
            layer = out.copy()
            cv2.fillPoly(layer, [pts.round().astype(np.int32)], _rgb(pa.fill_color))
            a = float(pa.fill_color.a)
            out = cv2.addWeighted(layer, a, out, 1 - a, 0)
        cv2.polylines(out, [pts.round().astype(np.int32)], closed, color,
                      max(1, round(pa.thickness)), cv2.LINE_AA)  # fmt: skip
    for t in ann.texts:
        x, y = round(t.position.x * scale), round(t.position.y * scale)
        (w, h), _ = cv2.getTextSize(t.text, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
        y = max(h + 2, y)
        cv2.rectangle(out, (x, y - h - 3), (x + w + 2, y + 2), (0, 0, 0), -1)
        cv2.putText(out, t.text, (x + 1, y - 1), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                    _rgb(t.text_color), 1, cv2.LINE_AA)  # fmt: skip
    return out


def episode_annotations(ep: Episode) -> dict[str, list[ImageAnnotations | None]]:
    """camera -> the annotations of each aligned sample: the recording's own topic, else
    rebuilt from its simulator masks (a demonstration) or FO detections (a rollout)."""
    raw = read_mcap(ep.path)
    out: dict[str, list[ImageAnnotations | None]] = {}
    for cam in ep.cameras:
        by_tick: dict[int, ImageAnnotations] = {}
        for m in raw.messages.get(fox.ANNOTATIONS_TOPIC.format(cam), []):
            a = ImageAnnotations()
            a.ParseFromString(m.data)
            by_tick[m.sequence] = a
        if not by_tick:  # a recording from before the Foxglove topics
            info = (ep.meta.get("cameras") or {}).get(cam, {})
            for m in raw.messages.get(DETECTIONS_TOPIC.format(cam), []):
                if info.get("width") and info.get("height"):
                    by_tick[m.sequence] = fox.annotations_from_detections(
                        json.loads(m.data), int(info["width"]), int(info["height"]), 0)
            if not by_tick and ep.has_masks:
                roles = {str(ep.meta[k]): k for k in ("passive", "active") if ep.meta.get(k)}
                for i, tick in enumerate(ep.ticks):
                    by_tick[int(tick)] = fox.annotations_from_masks(ep.masks(cam, i), roles, 0)
        out[cam] = [by_tick.get(int(t)) for t in ep.ticks]
    return out


def _caption(tile: np.ndarray, text: str) -> None:
    cv2.rectangle(tile, (0, 0), (tile.shape[1], 16), (255, 255, 255), -1)
    cv2.putText(tile, text, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)


def _traces(width: int, times: np.ndarray, series: list[tuple[str, np.ndarray, tuple]],
            marks: np.ndarray, title: str) -> np.ndarray:  # fmt: skip
    """One plot panel: each series against time, its legend, the shown frames as lines."""
    panel = np.full((PLOT_H, width, 3), 255, np.uint8)
    left, right, top, bottom = 46, 8, 18, 18
    w, h = width - left - right, PLOT_H - top - bottom
    values = np.concatenate([v[np.isfinite(v)] for _, v, _ in series]) if series else np.zeros(1)
    lo, hi = (float(values.min()), float(values.max())) if values.size else (0.0, 1.0)
    if hi - lo < 1e-9:
        lo, hi = lo - 0.5, hi + 0.5
    t0, t1 = float(times[0]), float(times[-1]) if len(times) > 1 else float(times[0]) + 1.0

    def x(t: float) -> int:
        return left + round((t - t0) / max(t1 - t0, 1e-9) * w)

    def y(v: float) -> int:
        return top + round((hi - v) / (hi - lo) * h)

    cv2.rectangle(panel, (left, top), (left + w, top + h), (180, 180, 180), 1)
    for t in marks:
        cv2.line(panel, (x(t), top), (x(t), top + h), (210, 210, 210), 1)
    for v in (lo, hi):
        cv2.putText(panel, f"{v:.2f}", (2, y(v) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                    (90, 90, 90), 1, cv2.LINE_AA)  # fmt: skip
    cv2.putText(panel, title, (left, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                cv2.LINE_AA)  # fmt: skip
    lx = left + 8 + cv2.getTextSize(title, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)[0][0] + 12
    for name, v, color in series:
        ok = np.isfinite(v)
        pts = np.array([[x(t), y(val)] for t, val in zip(times[ok], v[ok], strict=True)],
                       np.int32)  # fmt: skip
        if len(pts) > 1:
            cv2.polylines(panel, [pts], False, color, 1, cv2.LINE_AA)
        cv2.line(panel, (lx, 9), (lx + 14, 9), color, 2)
        cv2.putText(panel, name, (lx + 17, 13), cv2.FONT_HERSHEY_SIMPLEX, 0.35, (0, 0, 0), 1,
                    cv2.LINE_AA)  # fmt: skip
        lx += 24 + cv2.getTextSize(name, cv2.FONT_HERSHEY_SIMPLEX, 0.35, 1)[0][0]
    cv2.putText(panel, f"{t0:.1f} s", (left, PLOT_H - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                (90, 90, 90), 1, cv2.LINE_AA)  # fmt: skip
    end = f"{t1:.1f} s"
    ew = cv2.getTextSize(end, cv2.FONT_HERSHEY_SIMPLEX, 0.35, 1)[0][0]
    cv2.putText(panel, end, (left + w - ew, PLOT_H - 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                (90, 90, 90), 1, cv2.LINE_AA)  # fmt: skip
    return panel


def show_episode(ep: Episode, frames: int = 6, tile: int = 224) -> np.ndarray:
    """The strip of one episode (RGB): a row of `frames` annotated frames per camera, then
    the joint and the gripper traces."""
    if not len(ep):
        raise FomtoolError(f"{ep.name} has no aligned samples to show")
    idx = np.unique(np.linspace(0, len(ep) - 1, frames).round().astype(int))
    annotations = episode_annotations(ep)
    rows = []
    for cam in ep.cameras:
        tiles = []
        for i in idx:
            img = ep.image(cam, int(i))
            s = tile / max(img.shape[:2])
            small = cv2.resize(img, (round(img.shape[1] * s), round(img.shape[0] * s)),
                               interpolation=cv2.INTER_AREA)  # fmt: skip
            ann = annotations[cam][int(i)]
            if ann is not None:
                small = draw_annotations(small, ann, s)
            canvas = np.full((tile, tile, 3), 255, np.uint8)
            canvas[: small.shape[0], : small.shape[1]] = small
            _caption(canvas, f"{cam}  {ep.times[i]:.1f} s")
            tiles.append(canvas)
        rows.append(np.concatenate(tiles, axis=1))
    strip = np.concatenate(rows, axis=0)
    width = strip.shape[1]
    times, marks = ep.times, ep.times[idx]
    joints = _traces(width, times, [(f"j{k + 1}", ep.joints[:, k], JOINT_COLORS[k])
                                    for k in range(ep.joints.shape[1])], marks,
                     "joints (rad)")  # fmt: skip
    grip = _traces(width, times, [("state", ep.gripper * 1000, (0, 0, 0)),
                                  ("action", ep.action_gripper * 1000, (230, 25, 75))], marks,
                   "gripper (mm)")  # fmt: skip
    head = np.full((22, width, 3), 255, np.uint8)
    m = ep.meta
    title = (f"{ep.name}  {m.get('task', '')}: {m.get('active', '')} -> {m.get('passive', '')}"
             f"  {len(ep)} ticks  success {m.get('success')}")  # fmt: skip
    cv2.putText(head, title, (4, 15), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    return np.concatenate([head, strip, joints, grip], axis=0)


def write_show(path: Path, out: Path, frames: int = 6, tile: int = 224) -> dict[str, Any]:
    """`fomtool demos show`: the strip of the episode at `path`, written as a PNG at `out`."""
    from fomtool.data.images import encode_image
    from fomtool.workspace import atomic_write_bytes, check_writable

    out = check_writable(Path(out), "output file")
    if out.suffix.lower() != ".png":
        raise FomtoolError(f"--out {out}: give a .png file name")
    ep = read_episode(path)
    img = show_episode(ep, frames, tile)
    atomic_write_bytes(out, encode_image(img, ".png"))
    return {"episode": str(ep.path), "out": str(out), "frames": int(min(frames, len(ep))),
            "cameras": list(ep.cameras), "ticks": len(ep), "size": [img.shape[1], img.shape[0]]}
