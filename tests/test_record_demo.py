"""record-demo into MCAP in the simulated lab: episodes read back with the expected topics,
counts and 10 Hz timing; a recording killed with SIGKILL still reads back; SIGTERM ends
cleanly; re-running adds episodes; bad inputs give one clear line."""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from fomtool.data import episodes as R
from fomtool.robots.piper import protocol as P
from fomtool.workspace import Workspace

TASK = ["--task", "Collect_Can", "--active", "red_can_1", "--passive", "basket"]


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> Path:
    """A workspace with the simulated world (SYN-30, with the arm)."""
    from fomtool.sim.world import generate_world, write_world

    root = tmp_path_factory.mktemp("demo_ws")
    write_world(Workspace.create(root), generate_world(0))
    return root


@pytest.fixture(scope="module")
def two_episodes(ws):
    """Two 2.5 s episodes recorded through the CLI (in-process)."""
    from typer.testing import CliRunner

    from fomtool.cli import app

    r = CliRunner().invoke(app, ["record-demo", *TASK, "--robot", "sim", "--episodes", "2",
                                 "--max-seconds", "2.5", "--seed", "4", "--json", "-w", str(ws)],
                           catch_exceptions=False)  # fmt: skip
    assert r.exit_code == 0, r.stderr
    return json.loads(r.stdout)


def one_line_error(r) -> str:
    assert r.exit_code == 1, (r.stdout, r.stderr)
    err = r.stderr.strip()
    assert err.startswith("fomtool: error: ") and "\n" not in err, err
    return err


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_two_episodes_read_back(ws, two_episodes):
    out = two_episodes
    assert out["episodes"] == 2 and out["robot"] == "sim"
    folder = Workspace.open(ws).demos_dir("Collect_Can")
    paths = R.episode_paths(folder)
    assert [p.name for p in paths] == ["episode_000000.mcap", "episode_000001.mcap"]
    for i, path in enumerate(paths):
        ep = R.read_episode(path)
        assert ep.complete and ep.finished and ep.meta["end_reason"] == "max_seconds"
        assert ep.meta["task"] == "Collect_Can" and ep.meta["active"] == "red_can_1"
        assert ep.meta["passive"] == "basket" and ep.meta["robot"] == "sim"
        assert ep.meta["episode_seed"] == [4, i, 0] and ep.meta["success"] is False
        assert set(ep.topic_counts) == {"/cam/static", "/cam/wrist", "/robot/state",
                                        "/robot/action", "/can/raw", "/tick",
                                        "/sim/masks/static", "/sim/masks/wrist",
                                        # the Foxglove-native ones (tests/test_demos_viewing.py)
                                        "/robot/joint_states", "/tf",
                                        "/cam/static/calibration", "/cam/wrist/calibration",
                                        "/cam/static/annotations",
                                        "/cam/wrist/annotations"}  # fmt: skip
        # 25 ticks at exactly 10 Hz of simulated time, one message per tick per topic
        assert len(ep) == 25
        for topic in ("/cam/static", "/cam/wrist", "/robot/state", "/robot/action", "/tick"):
            assert ep.topic_counts[topic] == 25
        np.testing.assert_allclose(ep.times, np.arange(25) * 0.1, atol=1e-9)
        assert [t["overrun"] for t in ep.tick_records] == [False] * 25
        raw = R.read_mcap(path)
        log = np.array([m.log_time for m in raw.messages["/robot/state"]])
        assert np.all(np.diff(log) == 100_000_000)  # ns
        # raw CAN: 200 Hz feedback and 50 Hz leader frames of simulated time
        frames = list(ep.can_frames())
        t_last = ep.times[-1]
        ids = [f[1] for f in frames]
        assert ids.count(P.JOINT_FEEDBACK_IDS[0]) == 1 + round(200 * t_last)
        assert ids.count(P.JOINT_TARGET_IDS[0]) == 1 + round(50 * t_last)
        assert ids.count(P.MOTOR_LOW_SPEED_IDS[0]) == 1 + round(50 * t_last)
        log_s = np.array([f[0] for f in frames])
        assert np.all(np.diff(log_s) >= 0) and log_s[-1] == pytest.approx(t_last)
        # state = the follower's feedback, action = the leader's command; both move
        s = ep[len(ep) - 1]
        assert s.joints_rad.shape == (6,) and s.action_joints_rad.shape == (6,)
        assert np.abs(ep.joints[-1] - ep.joints[0]).max() > 0.05
        assert np.abs(ep.action_joints - ep.joints).max() < 0.2  # the follower tracks
        assert 0.0 <= s.gripper_m <= 0.0705
        img = s.images["wrist"]
        assert img.shape == (336, 336, 3) and img.dtype == np.uint8 and img.std() > 5
        assert np.isfinite(ep.end_pose).all()
        # end pose and joints of one state describe the same instant (the flange FK)
        from fomtool.sim.arm import piper_fk

        fk_mm = np.array([piper_fk(q)[0] for q in ep.joints])
        assert np.abs(ep.end_pose[:, :3] * 1000 - fk_mm).max() < 0.01  # was 0.57 mm
        # the simulator's instance masks of each frame: the active FO and the basket are
        # seen by the static camera, masks are disjoint and inside the image
        assert ep.has_masks and ep.topic_counts["/sim/masks/static"] == 25
        m = ep.masks("static", 0)
        assert {"red_can_1", "basket"} <= set(m)
        assert m["red_can_1"].shape == (336, 336) and 0 < m["red_can_1"].sum() < 336 * 336 / 4
        assert not (m["red_can_1"] & m["basket"]).any()


def test_iter_samples_and_demos_cli(ws, two_episodes, cli):
    folder = Workspace.open(ws).demos_dir("Collect_Can")
    samples = list(R.iter_samples(folder))
    assert len(samples) == 50
    assert [s.tick for s in samples[:3]] == [0, 1, 2] and samples[25].tick == 0
    r = cli("demos", "info", "Collect_Can", "-w", ws, "--json")
    assert r.exit_code == 0, r.stderr
    info = json.loads(r.stdout)
    assert info["episodes"] == 2 and info["ticks"] == 50 and info["complete"] == 2
    assert info["topics"]["/cam/static"] == 50
    r = cli("demos", "validate", "-w", ws, "--json")
    assert r.exit_code == 0, r.stderr
    v = json.loads(r.stdout)
    assert v["valid"] == 2 and all(row["rate_hz"] == 10.0 for row in v["items"])


def test_rerun_adds_episodes_and_never_overwrites(ws, two_episodes, cli):
    folder = Workspace.open(ws).demos_dir("Collect_Can")
    before = {p.name: digest(p) for p in R.episode_paths(folder)}
    r = cli("record-demo", *TASK, "--robot", "sim", "--max-seconds", "0.5", "-w", ws, "--json")
    assert r.exit_code == 0, r.stderr
    after = {p.name: digest(p) for p in R.episode_paths(folder)}
    assert set(after) == set(before) | {"episode_000002.mcap"}
    assert all(after[k] == v for k, v in before.items())
    ep = R.read_episode(folder / "episode_000002.mcap")
    assert len(ep) == 5 and ep.meta["episode_seed"] == [0, 2, 0]


def _start_recording(ws: Path, task: str, seconds: float) -> subprocess.Popen:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "HF_HUB_OFFLINE": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "fomtool.cli", "record-demo", "--task", task, "--active",
         "blue_box_1", "--passive", "goal_pad", "--robot", "sim", "--max-seconds", str(seconds),
         "-w", str(ws), "--quiet"],
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env,
    )  # fmt: skip


def _wait_for_ticks(partial: Path, proc: subprocess.Popen, n: int, timeout: float = 120) -> int:
    """Wait until the partial file reads back at least n aligned samples."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        assert proc.poll() is None, proc.stderr.read().decode()
        if partial.exists():
            try:
                got = len(R.read_episode(partial))
            except Exception:  # noqa: BLE001 - the file is just being created
                got = -1
            if got >= n and partial.exists():
                return got
        time.sleep(0.2)
    proc.kill()
    raise AssertionError(f"{partial} never held {n} ticks")


def test_sigkill_mid_episode_reads_back_up_to_the_last_chunk(tmp_path, ws):
    folder = Workspace.open(ws).demos_dir("Push_Box")
    final = R.next_episode_path(folder)
    partial = final.with_name(final.name + ".partial")
    proc = _start_recording(ws, "Push_Box", 60)
    seen = _wait_for_ticks(partial, proc, 12)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=10)
    assert not final.exists()
    ep = R.read_episode(partial)
    assert not ep.complete and not ep.finished
    assert len(ep) >= seen and len(ep) % 10 == 0  # whole flushed chunks (1 s each)
    np.testing.assert_allclose(ep.times, np.arange(len(ep)) * 0.1, atol=1e-9)
    assert ep.meta["task"] == "Push_Box" and ep.meta["active"] == "blue_box_1"
    assert ep.image("static", len(ep) - 1).shape == (336, 336, 3)
    row = R.validate_episode(ep)
    assert any("incomplete: interrupted" in p for p in row["problems"])
    from typer.testing import CliRunner

    from fomtool.cli import app

    r = CliRunner().invoke(app, ["demos", "validate", "Push_Box", "-w", str(ws)])
    assert r.exit_code == 1 and "failed validation" in r.stderr
    # the next recording takes the next number: the partial file is kept
    assert R.next_episode_path(folder) != final
    partial.unlink()


@pytest.mark.parametrize("sig,status", [(signal.SIGTERM, 143), (signal.SIGINT, 130)],
                         ids=["SIGTERM", "SIGINT"])  # fmt: skip
def test_signal_ends_the_episode_cleanly_with_its_exit_status(ws, sig, status):
    """The episode finishes cleanly, and the exit status says a signal stopped the run."""
    folder = Workspace.open(ws).demos_dir("Lid_Cup")
    final = R.next_episode_path(folder)
    partial = final.with_name(final.name + ".partial")
    proc = subprocess.Popen(
        [sys.executable, "-m", "fomtool.cli", "record-demo", "--task", "Lid_Cup", "--active",
         "black_lid_2", "--passive", "red_cup_1", "--robot", "sim", "--episodes", "3",
         "--max-seconds", "60", "-w", str(ws), "--json"],
        stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
    )  # fmt: skip
    _wait_for_ticks(partial, proc, 10)
    proc.send_signal(sig)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == status, err.decode()
    line = "fomtool: terminated" if sig == signal.SIGTERM else "fomtool: interrupted"
    assert err.decode().strip().splitlines()[-1] == line  # the line every stage prints
    summary = json.loads(out)
    assert summary["episodes"] == 1 and summary["stopped_by"] == f"signal {sig.name}"
    ep = R.read_episode(final)
    assert ep.complete and ep.meta["end_reason"] == f"signal {sig.name}" and len(ep) >= 10
    assert not partial.exists()


def test_keys_in_a_terminal_rerecord_then_stop(ws):
    """Under a terminal (a pty): `r` discards the episode and records it again, `q` stops."""
    import pty

    folder = Workspace.open(ws).demos_dir("Lid_Cup")
    final = R.next_episode_path(folder)
    partial = final.with_name(final.name + ".partial")
    master, slave = pty.openpty()
    proc = subprocess.Popen(
        [sys.executable, "-m", "fomtool.cli", "record-demo", "--task", "Lid_Cup", "--active",
         "white_lid_3", "--passive", "pink_cup_1", "--robot", "sim", "--episodes", "5",
         "--max-seconds", "60", "-w", str(ws), "--json"],
        stdin=slave, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
        env={**os.environ, "HF_HUB_OFFLINE": "1"},
    )  # fmt: skip
    os.close(slave)
    try:
        _wait_for_ticks(partial, proc, 0)  # the episode has begun (its metadata is written)
        os.write(master, b"r")
        end = time.monotonic() + 60
        while time.monotonic() < end:  # the same episode number, second attempt
            try:
                ep = R.read_episode(partial)
                if ep.meta["episode_seed"][2] == 1:
                    break
            except Exception:  # noqa: BLE001 - between discard and the first chunk
                pass
            time.sleep(0.2)
        os.write(master, b"q")
        out, err = proc.communicate(timeout=60)
    finally:
        os.close(master)
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err.decode()
    summary = json.loads(out)
    assert summary["episodes"] == 1 and summary["stopped_by"] == "key"
    ep = R.read_episode(final)
    assert ep.complete and ep.meta["episode_seed"][2] == 1 and ep.meta["end_reason"] == "key"
    assert "discarded" in err.decode()


def test_wall_clock_loop_against_the_live_arm(tmp_path):
    """The real-robot path: wall clock, LeaderSniffer.check_teleop, threaded-style cameras,
    against the simulated arm running live with a leader thread on the bus."""
    import threading

    import can
    import mujoco

    from fomtool.cameras.base import Frame
    from fomtool.robots.controls import Controls
    from fomtool.robots.loop import WallClock
    from fomtool.robots.piper.driver import LeaderSniffer
    from fomtool.robots.record import record_episode
    from fomtool.robots.robot import CanTap
    from fomtool.sim import arm as A
    from fomtool.sim.piper import SimPiper

    model = mujoco.MjModel.from_xml_string(A.arm_test_scene_xml())
    sim = SimPiper(A.Arm(model, mujoco.MjData(model)))
    sim.reset()
    sim.start()
    stop = threading.Event()

    def leader():
        tx = can.Bus(interface="virtual", channel=sim.channel)
        q = P.rad_to_mdeg(A.READY_Q)
        while not stop.wait(0.02):
            for m in [
                P.encode_motion_control(),
                *P.encode_joint_targets(q),
                P.encode_gripper(0.05),
            ]:
                tx.send(m)
        tx.shutdown()

    class Still:
        live, info = True, {"kind": "test"}

        def read(self):
            now = time.monotonic()
            return Frame(np.zeros((32, 32, 3), np.uint8), now, 0, {"receive_time": now})

    class Live:
        robot, clock, tap = "test", WallClock(), CanTap()
        cameras = {"static": Still(), "wrist": Still()}
        rx = can.Bus(interface="virtual", channel=sim.channel)
        sniffer = LeaderSniffer(rx, "virtual", watchdog_s=1.0)

        def observe(self, t):
            return self.sniffer.check_teleop()

        def grab(self, name):
            return self.cameras[name].read()

        def episode_over(self):
            return None

    thread = threading.Thread(target=leader, daemon=True)
    thread.start()
    s = Live()
    s.sniffer.add_listener(s.tap)
    s.sniffer.connect(timeout=3.0)
    for _ in range(100):
        if s.sniffer.action() is not None:
            break
        time.sleep(0.02)
    writer = R.EpisodeWriter(tmp_path / "episode_000000.mcap", {"task": "t"}, list(s.cameras))
    s.clock.start()
    t0 = time.time()
    try:
        with Controls(keys=False) as controls:
            out = record_episode(s, writer, 1.0, controls)
        writer.finish({"complete": True, "end_reason": out.end_reason})
    finally:
        stop.set()
        thread.join()
        s.sniffer.close()
        s.rx.shutdown()
        sim.close()
    assert out.end_reason == "max_seconds" and out.ticks + out.skipped == 10
    ep = R.read_episode(tmp_path / "episode_000000.mcap")
    assert ep.complete and len(ep) == out.ticks
    np.testing.assert_allclose(ep.action_gripper, 0.05, atol=1e-6)
    np.testing.assert_allclose(ep.action_joints[0], A.READY_Q, atol=2e-5)
    raw = R.read_mcap(tmp_path / "episode_000000.mcap")
    log_s = np.array([m.log_time for m in raw.messages["/tick"]]) / 1e9
    assert abs(log_s[0] - t0) < 1.0  # Unix time on the real robot's timeline
    # the live arm's ~3000 frames/s were recorded (a quarter of that leaves room for a loaded
    # machine: the strict arm's follower tick is slower, and CI shares two cores)
    assert out.can_frames > 0.25 * 3000 * 0.9


# ---------------------------------------------------------------------------------------------
# Bad input: one clear line


def test_unknown_or_wrong_fo(ws, cli):
    err = one_line_error(cli("record-demo", "--task", "Collect_Can", "--active", "nope_can",
                             "--passive", "basket", "--robot", "sim", "-w", ws))  # fmt: skip
    assert "nope_can" in err
    err = one_line_error(cli("record-demo", "--task", "Collect_Can", "--active", "blue_box_1",
                             "--passive", "basket", "--robot", "sim", "-w", ws))  # fmt: skip
    assert "needs a can" in err and "red_can_1" in err
    err = one_line_error(cli("record-demo", "--task", "Stack_Cups", "--active", "red_can_1",
                             "--passive", "basket", "--robot", "sim", "-w", ws))  # fmt: skip
    assert "unknown task" in err


def test_no_world(tmp_path, cli):
    Workspace.create(tmp_path)
    err = one_line_error(cli("record-demo", *TASK, "--robot", "sim", "-w", tmp_path))
    assert "sim world" in err


def _piper_ws(tmp_path: Path, static: str, wrist: str) -> Path:
    from fomtool.data.images import write_image

    ws = Workspace.create(tmp_path)
    ws.upsert_card("red_can_1", phrase="red can", category="can")
    ws.upsert_card("basket", phrase="brown basket", category="basket")
    frames = tmp_path / "frames"
    for i in range(3):
        write_image(frames / f"{i:04d}.jpg", np.full((48, 64, 3), 40 * i, np.uint8))
    toml = (tmp_path / "fomtool.toml").read_text()
    toml = toml.replace('static = "sim"', f'static = "{static}"').replace(
        'wrist = "sim"', f'wrist = "{wrist}"')  # fmt: skip
    (tmp_path / "fomtool.toml").write_text(toml)
    return tmp_path


def test_piper_without_can_interface(tmp_path, cli):
    root = _piper_ws(tmp_path, str(tmp_path / "frames"), str(tmp_path / "frames"))
    err = one_line_error(cli("record-demo", *TASK, "--robot", "piper", "-w", root))
    assert "CAN interface can0" in err


def test_piper_missing_camera(tmp_path, cli):
    root = _piper_ws(tmp_path, "/nonexistent/camera", str(tmp_path / "frames"))
    err = one_line_error(cli("record-demo", *TASK, "--robot", "piper", "-w", root))
    assert "camera" in err and "/nonexistent/camera" in err
    root2 = _piper_ws(tmp_path / "b", "sim", "sim")
    err = one_line_error(cli("record-demo", *TASK, "--robot", "piper", "-w", root2))
    assert "cameras.static is 'sim'" in err


# ---------------------------------------------------------------------------------------------
# Damaged files, concurrent recordings, partial episodes in the summaries


def _copy(ws: Path, tmp_path: Path, name: str = "episode_000000.mcap",
          as_name: str | None = None) -> Path:  # fmt: skip
    import shutil

    folder = tmp_path / "demos" / "Collect_Can"
    folder.mkdir(parents=True, exist_ok=True)
    dst = folder / (as_name or name)
    shutil.copy(Workspace.open(ws).demos_dir("Collect_Can") / name, dst)
    return dst


BARE_NAMES = ("Error", "EndOfFile", "Exception", "InvalidMagic")


def test_finished_file_missing_its_last_bytes_fails_validation(ws, two_episodes, tmp_path):
    path = _copy(ws, tmp_path)
    path.write_bytes(path.read_bytes()[:-4])  # the closing magic cut short
    ep = R.read_episode(path)
    assert not ep.finished and not ep.complete
    row = R.validate_episode(ep)
    assert row["end"] == "damaged"
    assert any("closing magic" in p for p in row["problems"]), row["problems"]
    summary, _ = R.validate_demos(path.parent)
    assert summary["invalid"] == [path.name]
    assert not any(n in p for p in row["problems"] for n in BARE_NAMES)


def test_flipped_bit_in_a_chunk_skips_that_chunk_only(ws, two_episodes, tmp_path):
    from mcap.reader import make_reader

    path = _copy(ws, tmp_path)
    with open(path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes,
                        key=lambda c: c.chunk_start_offset)  # fmt: skip
    assert len(chunks) == 3  # 2.5 s, a chunk per second
    data = bytearray(path.read_bytes())
    c = chunks[1]
    data[c.chunk_start_offset + c.chunk_length // 2] ^= 0x10  # one bit, mid-chunk
    path.write_bytes(bytes(data))
    ep = R.read_episode(path)
    assert ep.finished and not ep.complete
    assert len(ep.damaged) == 1 and ep.damaged[0].startswith("chunk 2 of 3")
    assert ep.ticks[0] == 0 and ep.ticks[-1] == 24  # what comes after the bad chunk is there
    assert 5 <= len(ep) <= 20
    row = R.validate_episode(ep)
    assert row["end"] == "damaged"
    assert any(p.startswith("damaged: chunk 2 of 3") for p in row["problems"])
    assert not any("interrupted" in p for p in row["problems"])
    assert not any(n in p for p in row["problems"] for n in BARE_NAMES)


def test_second_recording_takes_the_next_number_when_its_choice_was_taken(ws, cli,
                                                                          monkeypatch):
    """Two record-demo runs on one folder: the other run created the .partial of the number
    this one chose, between the choice and the file."""
    import fomtool.robots.record as rec

    folder = Workspace.open(ws).demos_dir("Collect_Can")
    chosen = R.next_episode_path(folder)
    n = int(chosen.name[8:14])
    theirs = chosen.with_name(chosen.name + ".partial")
    theirs.write_bytes(b"")  # the other run's claim
    monkeypatch.setattr(rec, "next_episode_path", lambda f: chosen)
    try:
        r = cli("record-demo", *TASK, "--robot", "sim", "--max-seconds", "0.3", "-w", ws,
                "--json")  # fmt: skip
        assert r.exit_code == 0, r.stderr
        mine = folder / f"episode_{n + 1:06d}.mcap"
        assert json.loads(r.stdout)["items"][0]["episode"] == mine.name
        assert R.read_episode(mine).complete and theirs.read_bytes() == b""
    finally:
        theirs.unlink(missing_ok=True)
        (folder / f"episode_{n + 1:06d}.mcap").unlink(missing_ok=True)


def test_demos_info_keeps_partials_apart_and_lists_unreadable_files(ws, two_episodes, tmp_path,
                                                                    cli):  # fmt: skip
    done = _copy(ws, tmp_path)
    part = _copy(ws, tmp_path, "episode_000001.mcap", "episode_000001.mcap.partial")
    data = part.read_bytes()
    part.write_bytes(data[: len(data) * 2 // 3])  # killed mid-recording
    (done.parent / "episode_000002.mcap").write_bytes(b"not an mcap file at all")
    summary, rows = R.demos_info(done.parent)
    assert [r["episode"] for r in rows] == [done.name, part.name, "episode_000002.mcap"]
    assert summary["episodes"] == 1 and summary["ticks"] == 25  # complete ones only
    assert summary["partial"]["episodes"] == 1 and 0 < summary["partial"]["ticks"] < 25
    assert summary["unreadable"] == ["episode_000002.mcap"]
    assert rows[2]["end"] == "unreadable" and "not a readable MCAP file" in rows[2]["error"]
    assert rows[1]["end"] == "interrupted"
    r = cli("demos", "info", str(done.parent), "-w", ws, "--json")
    assert r.exit_code == 0, r.stderr
    assert json.loads(r.stdout)["unreadable"] == ["episode_000002.mcap"]


def test_validate_problems_read_at_80_columns(ws, two_episodes, tmp_path, cli):
    done = _copy(ws, tmp_path)
    part = _copy(ws, tmp_path, "episode_000001.mcap", "episode_000001.mcap.partial")
    data = part.read_bytes()
    part.write_bytes(data[: len(data) // 2])
    r = cli("demos", "validate", str(done.parent), "-w", ws)
    assert r.exit_code == 1
    lines = r.stdout.splitlines()
    assert max(len(line) for line in lines) <= 80
    # the problem is one readable sentence, not slivers of a narrow table cell
    text = " ".join(line.strip() for line in lines)
    assert "interrupted; read up to its last complete chunk" in text, r.stdout
    assert "episode_000001.mcap.partial" in r.stdout  # names are not cut either
    assert not any(n in r.stdout for n in BARE_NAMES)


def test_orphan_partial_gets_advice_and_prune_removes_it(tmp_path, cli):
    ws = Workspace.create(tmp_path / "ws")
    folder = ws.demos_dir("Collect_Can")
    writer = R.EpisodeWriter(folder / "episode_000000.mcap", {"task": "Collect_Can"},
                             ["static"])  # fmt: skip
    writer.abandon()  # died before its first tick
    (folder / "episode_000001.mcap.partial").write_bytes(b"")  # claimed, never written
    (folder / "episode_000002.mcap.partial").write_bytes(b"")  # a recording starting now
    summary, rows = R.validate_demos(folder, prune=True)
    assert summary["pruned"] == [] and len(rows) == 3  # nothing stale yet: none is pruned
    old = time.time() - 2 * R.ORPHAN_AFTER_S
    for name in ("episode_000000.mcap.partial", "episode_000001.mcap.partial"):
        os.utime(folder / name, (old, old))
    summary, rows = R.validate_demos(folder)
    rows = rows[:2]
    assert summary["invalid"] == ["episode_000000.mcap.partial", "episode_000001.mcap.partial",
                                  "episode_000002.mcap.partial"]  # fmt: skip
    for row in rows:
        assert any("demos validate --prune" in p for p in row["problems"]), row["problems"]
    r = cli("demos", "validate", "Collect_Can", "--prune", "-w", ws.root, "--json")
    out = json.loads(r.stdout)
    assert out["pruned"] == ["episode_000000.mcap.partial", "episode_000001.mcap.partial"]
    assert [p.name for p in folder.glob("episode_*")] == ["episode_000002.mcap.partial"]
