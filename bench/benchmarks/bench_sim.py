"""Speed of the simulated lab: world build, render ms/frame per camera and size, random
pretraining scenes/s, test-set images/s. Numbers are measured in this one run (2-core CPU,
software EGL on the reference machine); run with MUJOCO_GL=egl."""

from __future__ import annotations

import os
import tempfile
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from fomtool.sim.render import SceneRenderer  # noqa: E402
from fomtool.sim.scenes import place_objects, random_scene  # noqa: E402
from fomtool.sim.world import build_model, generate_world  # noqa: E402


def timed(fn, n: int) -> float:
    """Mean seconds per call over n calls, after one warm-up call."""
    fn()
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t) / n


def main() -> None:
    t = time.perf_counter()
    spec = generate_world(1000)
    t_gen = time.perf_counter() - t
    t = time.perf_counter()
    model = build_model(spec)
    t_build = time.perf_counter() - t
    print(f"world: generate {t_gen * 1e3:.0f} ms, build in memory {t_build * 1e3:.0f} ms")

    data = mujoco.MjData(model)
    rng = np.random.default_rng(0)
    place_objects(model, data, [o.id for o in spec.fos[:4]] + [spec.distractors[0].id], rng)
    for size in (336, 504):
        with SceneRenderer(model, size) as r:
            for cam in r.cameras:
                rgb = timed(lambda r=r, cam=cam: r.render(data, cam, segment=False), 10)
                both = timed(lambda r=r, cam=cam: r.render(data, cam), 10)
                print(
                    f"render {cam:10s} {size}: RGB {rgb * 1e3:.1f} ms, "
                    f"RGB+masks {both * 1e3:.1f} ms"
                )

    n = 40
    per = timed(lambda: random_scene(spec, model, rng, size=224), n)
    print(f"random_scene 224: {1 / per:.1f} scenes/s ({per * 1e3:.1f} ms)")

    from fomtool.sim.testset import make_testset
    from fomtool.sim.world import write_world
    from fomtool.workspace import Workspace

    with tempfile.TemporaryDirectory() as tmp:
        ws = Workspace.create(tmp)
        t = time.perf_counter()
        write_world(ws, generate_world(0))
        print(f"world: write SYN-30 to disk {(time.perf_counter() - t) * 1e3:.0f} ms")
        for kind in ("standard", "challenge"):
            t = time.perf_counter()
            make_testset(ws, f"bench_{kind}", kind, images=30, seed=1)
            dt = time.perf_counter() - t
            print(f"testset {kind} 504: {30 / dt:.2f} images/s")


if __name__ == "__main__":
    main()
