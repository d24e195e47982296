"""record-demo speed: recording ticks/s in simulation (and where a tick's time goes), CAN
frames decoded/s and written to MCAP/s, and the tick jitter of the wall-clock loop.
Everything printed is measured in this run.

    MUJOCO_GL=egl .venv/bin/python bench/benchmarks/bench_record.py [--seconds 6]

The wall-clock jitter run records from the simulated PiPER running live (its follower thread
at 200 Hz real time), a 50 Hz leader thread and two cheap synthetic cameras, so what is
measured is the loop's own scheduling, not rendering.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import can  # noqa: E402
import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from bench_can import feedback_group, rate  # noqa: E402

from fomtool.cameras.base import Frame  # noqa: E402
from fomtool.data.episodes import EpisodeWriter, read_episode  # noqa: E402
from fomtool.robots.controls import Controls  # noqa: E402
from fomtool.robots.loop import WallClock  # noqa: E402
from fomtool.robots.piper import protocol as P  # noqa: E402
from fomtool.robots.piper.driver import LeaderSniffer  # noqa: E402
from fomtool.robots.record import record_demos, record_episode  # noqa: E402
from fomtool.robots.robot import CanTap  # noqa: E402
from fomtool.sim import arm as A  # noqa: E402
from fomtool.sim.piper import SimPiper  # noqa: E402
from fomtool.sim.world import generate_world, write_world  # noqa: E402
from fomtool.workspace import Workspace  # noqa: E402


def bench_sim_recording(seconds: float) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        ws = Workspace.create(tmp)
        write_world(ws, generate_world(0))
        t = time.perf_counter()
        summary, rows = record_demos(ws, "Collect_Can", "red_can_1", "basket", "sim", episodes=2,
                                     max_seconds=seconds, keys=False)  # fmt: skip
        total = time.perf_counter() - t
        eps = [read_episode(ws.demos_dir("Collect_Can") / r["episode"]) for r in rows]
    ticks = sum(len(e) for e in eps)
    loop_wall = sum(e.meta["wall_s"] for e in eps)
    print(f"sim recording: {ticks} ticks ({ticks / 10:.1f} s simulated) in {loop_wall:.1f} s of "
          f"loop time = {ticks / loop_wall:.1f} ticks/s ({ticks / 10 / loop_wall:.2f}x real time);"
          f" {total:.1f} s with set-up")  # fmt: skip
    walls = np.concatenate([np.diff([t["wall_s"] for t in e.tick_records]) for e in eps])
    print(f"  wall time per tick: median {np.median(walls) * 1000:.0f} ms, "
          f"p90 {np.percentile(walls, 90) * 1000:.0f} ms")  # fmt: skip
    sched = np.concatenate([[t["actual_s"] - t["scheduled_s"] for t in e.tick_records]
                            for e in eps])  # fmt: skip
    print(f"  simulated-time tick jitter: max |actual - scheduled| = {np.abs(sched).max():.1e} s")
    bench_tick_parts()


def bench_tick_parts() -> None:
    """Where a simulated tick goes: physics + 200 Hz CAN, two renders, JPEG encoding."""
    from fomtool.data.images import encode_image
    from fomtool.sim.lab import SimLab
    from fomtool.sim.tasks import get_task
    from fomtool.sim.world import build_model

    spec = generate_world(0)
    lab = SimLab(spec, build_model(spec))
    lab.reset_episode(get_task("Collect_Can"), "red_can_1", "basket", np.random.default_rng(0))
    rx = can.Bus(interface="virtual", channel=lab.channel)
    n = 20
    t = time.perf_counter()
    for k in range(1, n + 1):
        lab.advance_to(k * 0.1)
        while rx.recv(timeout=0) is not None:
            pass
    t_sim = (time.perf_counter() - t) / n
    t = time.perf_counter()
    frames = [lab.cameras[c].read() for _ in range(n) for c in ("static", "wrist")]
    t_render = (time.perf_counter() - t) / n
    t = time.perf_counter()
    for f in frames:
        encode_image(f.image, ".jpg", 90)
    t_jpeg = (time.perf_counter() - t) / n
    rx.shutdown()
    lab.close()
    print(
        f"  per tick: physics + follower feedback + bus {t_sim * 1000:.0f} ms, "
        f"2 renders {t_render * 1000:.0f} ms, 2 JPEG encodes {t_jpeg * 1000:.1f} ms"
    )


def bench_can_paths() -> None:
    group = feedback_group()

    def decode_group() -> None:
        for m in group:
            P.decode(m)

    fps = rate(decode_group, 20_000 // len(group)) * len(group)
    print(f"CAN frames decoded: {fps:,.0f} frames/s ({fps / 3000:.0f}x one arm's 3000/s)")
    with tempfile.TemporaryDirectory() as tmp:
        w = EpisodeWriter(Path(tmp) / "episode_000000.mcap", {"task": "bench"}, [])
        n = 30_000
        t = time.perf_counter()
        for i in range(n):
            m = group[i % len(group)]
            w.can(m.arbitration_id, m.data, i * 1e-4, i * 100_000, i * 100_000)
        w.flush()
        dt = time.perf_counter() - t
        w.finish({"complete": True})
    print(f"CAN frames written to MCAP (JSON, zstd): {n / dt:,.0f} frames/s "
          f"({n / dt / 3000:.0f}x one arm)")  # fmt: skip


class _StillCamera:
    """A synthetic camera: the same small frame, stamped now (no rendering cost)."""

    live = True

    def __init__(self) -> None:
        self.info = {"kind": "bench"}
        self.image = np.random.default_rng(0).integers(0, 255, (336, 336, 3), dtype=np.uint8)
        self.n = 0

    def read(self) -> Frame:
        self.n += 1
        return Frame(self.image, time.monotonic(), self.n, {"receive_time": time.monotonic()})

    def close(self) -> None:
        pass


class _LiveSession:
    """The simulated PiPER running live, a 50 Hz leader thread echoing the arm's pose, and
    two still cameras: a Session for record_episode on the wall clock."""

    robot = "bench"

    def __init__(self) -> None:
        model = mujoco.MjModel.from_xml_string(A.arm_test_scene_xml())
        self.sim = SimPiper(A.Arm(model, mujoco.MjData(model)))
        self.sim.reset()
        self.clock = WallClock()
        self.cameras = {"static": _StillCamera(), "wrist": _StillCamera()}
        self.tap = CanTap()
        self.rx = can.Bus(interface="virtual", channel=self.sim.channel)
        self.sniffer = LeaderSniffer(self.rx, "virtual", watchdog_s=1.0)
        self.sniffer.add_listener(self.tap)
        self.sim.start()
        self._stop = threading.Event()
        self._leader = threading.Thread(target=self._lead, daemon=True)
        self._leader.start()
        self.sniffer.connect(timeout=3.0)
        end = time.monotonic() + 3.0
        while self.sniffer.action() is None and time.monotonic() < end:
            time.sleep(0.01)

    def _lead(self) -> None:
        tx = can.Bus(interface="virtual", channel=self.sim.channel)
        q = P.rad_to_mdeg(A.READY_Q)
        while not self._stop.wait(0.02):
            for m in [P.encode_motion_control(), *P.encode_joint_targets(q),
                      P.encode_gripper(0.07)]:  # fmt: skip
                tx.send(m)
        tx.shutdown()

    def begin(self, seed):
        self.clock.start()
        self.tap.drain()
        return {}

    def observe(self, t):
        return self.sniffer.check_teleop()

    def grab(self, name):
        return self.cameras[name].read()

    def episode_over(self):
        return None

    def end(self):
        return {}

    def close(self) -> None:
        self._stop.set()
        self._leader.join()
        self.sniffer.close()
        self.rx.shutdown()
        self.sim.close()


def bench_wall_jitter(seconds: float) -> None:
    session = _LiveSession()
    with tempfile.TemporaryDirectory() as tmp:
        writer = EpisodeWriter(Path(tmp) / "episode_000000.mcap", {"task": "bench"},
                               list(session.cameras))  # fmt: skip
        session.begin(())
        with Controls(keys=False) as controls:
            out = record_episode(session, writer, seconds, controls)
        writer.finish({"complete": True})
    session.close()
    lag = np.array(out.lags) * 1000
    print(f"wall-clock loop ({out.ticks} ticks, live sim arm at 200 Hz, {out.can_frames} CAN "
          f"frames): tick start lag median {np.median(lag):.2f} ms, p99 "
          f"{np.percentile(lag, 99):.2f} ms, max {lag.max():.2f} ms; overruns (> 20 ms) "
          f"{out.overruns}, skipped ticks {out.skipped}")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=6.0, help="simulated seconds per episode")
    args = ap.parse_args()
    print(f"load average at start: {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    bench_sim_recording(args.seconds)
    bench_can_paths()
    bench_wall_jitter(args.seconds)


if __name__ == "__main__":
    main()
