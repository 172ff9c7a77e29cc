"""Conformance of `surgmoe ursim` with an independent RTDE client: SDU's ur_rtde (PyPI `ur-rtde`).

Starts the emulator, connects RTDEReceiveInterface at 500 Hz, reads actual_q, actual_TCP_pose,
robot_mode, safety_mode and timestamp, and checks them against the state the emulator announced
and that its timestamps only increase; the packet rate is printed as a figure. Prints 'ur-rtde conformance: N passed, M failed'.
Usage: python ur_rtde_receive.py PATH/TO/surgmoe
"""
import json
import math
import subprocess
import sys
import time

import rtde_receive

FIELDS = ["actual_q", "actual_TCP_pose", "robot_mode", "safety_mode", "timestamp"]


def main() -> int:
    binary = sys.argv[1]
    # ur_rtde always connects to port 30004.
    sim = subprocess.Popen([binary, "ursim", "--bind", "127.0.0.1:30004"], stdout=subprocess.PIPE, text=True)
    results = []

    def check(name, ok, detail=""):
        results.append(ok)
        print(f"  {'ok  ' if ok else 'FAIL'} {name} {detail}")

    try:
        announced = json.loads(sim.stdout.readline())
        receiver = rtde_receive.RTDEReceiveInterface("127.0.0.1", 500.0, FIELDS, False, False, -1)
        check("connects and negotiates the recipe", receiver.isConnected())
        q = receiver.getActualQ()
        check("actual_q matches the emulator", all(abs(a - b) < 1e-9 for a, b in zip(q, announced["actual_q"])), str(q))
        pose = receiver.getActualTCPPose()
        check(
            "actual_TCP_pose matches the emulator",
            all(abs(a - b) < 1e-9 for a, b in zip(pose, announced["actual_TCP_pose"])),
            str(pose),
        )
        check("robot_mode is RUNNING (7)", receiver.getRobotMode() == 7, str(receiver.getRobotMode()))
        check("safety_mode is NORMAL (1)", receiver.getSafetyMode() == 1, str(receiver.getSafetyMode()))

        # Protocol behaviour, not speed: the timestamps a peer reads must only ever increase, and
        # they must advance. The rate is printed as a figure (a busy machine lowers it; a test
        # that asserts it fails for reasons that are not bugs).
        seen = []
        start_ts = receiver.getTimestamp()
        began = time.monotonic()
        while time.monotonic() - began < 1.0:
            ts = receiver.getTimestamp()
            if not seen or ts != seen[-1]:
                seen.append(ts)
        elapsed_ts = receiver.getTimestamp() - start_ts
        check("timestamps never go backwards", all(b > a for a, b in zip(seen, seen[1:])), f"{len(seen)} values")
        check("the timestamp advances", elapsed_ts > 0.0, f"{elapsed_ts:.3f} s of controller time in 1 s")
        print(f"  rate (a figure, not a check): {len(seen)} distinct timestamps in 1 s of wall time")
        receiver.disconnect()
    except Exception as error:  # a failure of the peer is a failed check, never a crash of the run
        check("ur_rtde session", False, repr(error))
    finally:
        sim.terminate()
        sim.wait(timeout=10)

    passed = sum(results)
    print(f"ur-rtde conformance: {passed} passed, {len(results) - passed} failed")
    return 0 if all(results) and len(results) == 7 else 1


if __name__ == "__main__":
    sys.exit(main())
