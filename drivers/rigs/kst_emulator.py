"""`kst-emulator`: one arm of the simulated lab served as the KST server app serves a real one (drivers.arm.kst_sim),
for KST clients to run against without a robot. A console script of its own because it builds a whole simulated
rig (the arm needs its world, the other arm for collision checks): the emulator module stays a device beside the
others and imports no rig.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading

import numpy as np

from drivers.arm.kst import DEFAULT_PORT
from drivers.arm.kst_sim import ACCEPT_TIMEOUT_S, IDLE_TIMEOUT_S, KstEmulator

log = logging.getLogger(__name__)


def _version() -> str:
    """The installed package's version (drivers import nothing of the orchestrator, where the commit is read)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("pspd-lab")
    except PackageNotFoundError:
        return "unknown (not installed)"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="kst-emulator", description="""One simulated iiwa served as the KUKA Sunrise
Toolbox (KST) server app serves a real one, for KST clients to run against without a robot.

Like the app, it accepts one client within the accept window and serves it until `end`; then (unlike the app,
unless --once) it starts again for the next client. A client that leaves without `end` leaves it silent until it
is restarted (Ctrl+C and start it again), as on the cabinet.

Examples:
    kst-emulator                                  # 127.0.0.1:30001, the dumping arm, real-time motions
    kst-emulator --port 30002 --arm camera        # the camera arm on another port
    kst-emulator --speed 0 --once                 # motions end at once; exit after one client, like the KST app
    kst-emulator --late-clear 0.2                 # a main thread held up 200 ms after each reply: test a client
    kst-emulator --accept-timeout 0 --idle-timeout 0   # wait for a client forever, never drop a silent one

Output: nothing on stdout (it serves a socket); its log goes to stderr.
Exit codes: 0 the client(s) served until they ended, 1 no client connected within the accept window,
2 bad input or the port cannot be listened on.
""", formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--version", action="version", version=f"kst-emulator (pspd-lab) {_version()}")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1; the protocol has no "
                                                     "authentication, so think twice before binding others)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"TCP port (default {DEFAULT_PORT})")
    p.add_argument("--arm", choices=("dump", "camera"), default="dump",
                   help="which arm of the simulated rig (default dump)")
    p.add_argument("--speed", type=float, default=1.0, help="wall seconds per simulated motion second (default 1)")
    p.add_argument("--accept-timeout", type=float, default=ACCEPT_TIMEOUT_S, metavar="S",
                   help=f"the app ends if no client connects within S s of its start (default {ACCEPT_TIMEOUT_S:g}, "
                        "as the KST app; 0: wait forever)")
    p.add_argument("--idle-timeout", type=float, default=IDLE_TIMEOUT_S, metavar="S",
                   help=f"end the session of a client that sends nothing for S s, so it cannot lock others out "
                        f"(default {IDLE_TIMEOUT_S:g}; the cabinet has none; 0: never)")
    p.add_argument("--late-clear", type=float, default=0.0, metavar="S",
                   help="seconds from a main-thread reply to the server's clear of its command string; a line "
                        "arriving meanwhile is lost (default 0: the clear follows the reply, as on a cabinet whose "
                        "main thread is not held up)")
    p.add_argument("--once", action="store_true", help="end after the first client's session")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated rig (default 0)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(message)s")
    if (args.speed < 0 or args.late_clear < 0 or args.accept_timeout < 0 or args.idle_timeout < 0
            or not 0 <= args.port <= 65535):
        print("kst-emulator: --speed, --late-clear and the timeouts must be >= 0, --port in 0..65535",
              file=sys.stderr)
        return 2
    if args.host not in ("127.0.0.1", "::1", "localhost"):
        log.warning("binding %s: anyone who can reach it can move the simulated arm", args.host)
    from drivers.rigs.sim import build_sim_rig
    from drivers.robot.collision import CollisionChecker

    with build_sim_rig(seed=args.seed) as rig:
        other_role = "camera" if args.arm == "dump" else "dump"
        arm, other = rig.sim.arms[args.arm], rig.sim.arms[other_role]
        checker = CollisionChecker(rig.description, rig.models)

        def target_check(q: np.ndarray) -> None:
            # The other arm stands where the simulation has it (no client moves it here).
            checker.check({args.arm: q, other_role: other.true_joint_positions()}, "PTP target")

        emulator = KstEmulator(arm, host=args.host, port=args.port, speed_factor=args.speed, min_ack_gap_s=0.05,
                               accept_timeout_s=args.accept_timeout or None,
                               idle_timeout_s=args.idle_timeout or None, late_clear_s=args.late_clear,
                               once=args.once, target_check=target_check)
        try:
            emulator.start()
        except OSError as e:
            print(f"kst-emulator: cannot listen on {args.host}:{args.port}: {e.strerror or e}", file=sys.stderr)
            return 2
        log.info("serving the %s arm on %s:%d (speed factor %g, late clear %g s)", args.arm, *emulator.address,
                 args.speed, args.late_clear)
        old = {sig: signal.signal(sig, lambda *_: threading.Thread(target=emulator.close, daemon=True).start())
               for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            emulator.serve_forever()
        finally:
            for sig, handler in old.items():
                signal.signal(sig, handler)
    return 1 if emulator.accept_timed_out else 0


if __name__ == "__main__":
    sys.exit(main())
