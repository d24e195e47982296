"""PiPER CAN protocol speed: frames decoded/s and encoded/s, and the receive path end to end
(virtual bus -> receiver thread -> newest state). Everything printed is measured in this run.
The real arm puts about 3000 frames/s on the bus; the ratio printed says how much headroom
one core has.

    .venv/bin/python bench/benchmarks/bench_can.py
"""

from __future__ import annotations

import time
import uuid

import can
import numpy as np

from fomtool.robots.piper import protocol as P
from fomtool.robots.piper.driver import BusReader

ARM_FRAMES_PER_S = 3000  # notes/piper-can.md: what the vendor SDK sees from one arm


def feedback_group() -> list[can.Message]:
    """One 200 Hz feedback group as the arm sends it (with the low-speed frames)."""
    q = P.rad_to_mdeg([0.1, 0.5, -0.4, 0.2, -0.3, 0.6])
    frames = [
        P.encode_status(P.ArmStatus(1, 0, 1, 0, 1, 0, 0)),
        *P.encode_end_pose_feedback(P.EndPose(0.2, 0.0, 0.3, 0.0, 1.5, 0.1)),
        *P.encode_joint_feedback(q),
        P.encode_gripper_feedback(P.GripperFeedback(35000, 200, 0xC0)),
    ]
    frames += [P.encode_motor_high_speed(P.MotorHighSpeed(j, 100, 300, 5)) for j in range(1, 7)]
    frames += [
        P.encode_motor_low_speed(P.MotorLowSpeed(j, 240, 30, 30, 0x40, 0)) for j in range(1, 7)
    ]
    return frames


def rate(fn, n: int) -> float:
    """Calls per second over n calls, after a warm-up."""
    for _ in range(min(n, 1000)):
        fn()
    t = time.perf_counter()
    for _ in range(n):
        fn()
    return n / (time.perf_counter() - t)


def main() -> None:
    group = feedback_group()
    n = 20_000

    def decode_group() -> None:
        for m in group:
            P.decode(m)

    decode_fps = rate(decode_group, n // len(group)) * len(group)
    print(f"decode: {decode_fps:,.0f} frames/s  ({decode_fps / ARM_FRAMES_PER_S:.0f}x one arm)")

    q = P.rad_to_mdeg([0.1, 0.5, -0.4, 0.2, -0.3, 0.6])

    def encode_command() -> None:  # what the driver sends per control tick: 5 frames
        P.encode_motion_control(1, 1, 30)
        P.encode_joint_targets(q)
        P.encode_gripper(0.03, 1.0)

    encode_fps = rate(encode_command, n // 5) * 5
    print(f"encode (0x151, 0x155-0x157, 0x159): {encode_fps:,.0f} frames/s")
    ticks = rate(encode_command, n // 5)
    print(f"  = {ticks:,.0f} control ticks/s ({ticks / 50:.0f}x a 50 Hz command rate)")

    # End to end: a burst sent from this thread on a virtual bus, drained by the receiver thread.
    channel = f"bench-{uuid.uuid4().hex[:8]}"
    tx = can.Bus(interface="virtual", channel=channel)
    rx = can.Bus(interface="virtual", channel=channel)
    reader = BusReader(rx, [])
    reader.start()
    burst = 1000
    t = time.perf_counter()
    for _ in range(burst):
        for m in group:
            tx.send(m)
    sent = burst * len(group)
    while reader.frames < sent and time.perf_counter() - t < 30:
        time.sleep(0.001)
    dt = time.perf_counter() - t
    reader.stop()
    tx.shutdown()
    rx.shutdown()
    got = reader.frames
    print(f"virtual bus send + receiver thread decode: {got / dt:,.0f} frames/s "
          f"({got}/{sent} frames, {got / dt / ARM_FRAMES_PER_S:.1f}x one arm)")  # fmt: skip
    assert got == sent, "receiver lost frames"
    joints = reader.latest[P.JOINT_FEEDBACK_IDS[0]][0]
    assert np.allclose(joints.mdeg, q[:2])


if __name__ == "__main__":
    main()
