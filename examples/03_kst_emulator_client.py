"""The real arm driver against a simulated arm: the KST client speaking TCP to the KST emulator on loopback.

The arms of a real lab are driven through the KUKA Sunrise Toolbox (KST) server app on each cabinet, over a text
protocol on TCP (`drivers.arm.kst.KstArm`). `kst-emulator` serves one arm of the simulated lab the way that app
serves a real one, so the same client code runs without a robot: here it connects, reads the joints and the flange
pose, makes one joint motion, reads back where the arm went and disconnects (`end`), after which the emulator,
started with `--once` like the real app, exits.

    python examples/03_kst_emulator_client.py [--port N]

Takes about 5 s, most of it the emulator building its simulated lab. `--speed 0` makes its motions end at once.
"""

from __future__ import annotations

import argparse
import socket
import subprocess

import numpy as np

from _common import verb
from drivers.arm.kst import KstArm

JOINT = 6           # the flange's rotation (joint 7): turning it moves nothing else, so no collision to check
TURN_RAD = 0.1


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--port", type=int, default=0, help="loopback port (default: a free one)")
    args = p.parse_args()
    port = args.port or free_port()

    cmd = [verb("kst-emulator"), "--port", str(port), "--arm", "dump", "--speed", "0", "--once",
           "--accept-timeout", "60"]
    print("$", "kst-emulator", *cmd[1:], flush=True)
    emulator = subprocess.Popen(cmd)
    arm = KstArm("127.0.0.1", port, name="dump_arm", role="dump", refused_retry_s=0.2)
    try:
        arm.connect(timeout_s=60)   # refused until the emulator listens: retried every 0.2 s
        print("connected:", arm.identity()["protocol"], f"at 127.0.0.1:{port}")
        q0 = arm.joint_positions()
        pose = arm.flange_pose()
        print("joints (rad):", np.array2string(q0, precision=4))
        print("flange position (m, Sunrise World = the robot's base here):",
              np.array2string(np.asarray(pose.position), precision=4, suppress_small=True))
        target = q0.copy()
        target[JOINT] += TURN_RAD
        result = arm.move_to(target, velocity_override=0.5, timeout_s=30)
        q1 = arm.joint_positions()
        print(f"joint {JOINT + 1}: {q0[JOINT]:.4f} -> {q1[JOINT]:.4f} rad (asked {target[JOINT]:.4f}); "
              f"motion {result.duration_s:.3f} s")
    finally:
        arm.disconnect()        # sends `end`: the emulator's session ends, and with --once the emulator too
    code = emulator.wait(timeout=30)
    print(f"emulator exited with {code}")
    moved = abs(q1[JOINT] - target[JOINT]) < 1e-3 and np.allclose(np.delete(q1, JOINT), np.delete(q0, JOINT))
    return 0 if moved and code == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())
