"""Check a plan before anything moves: the protocol and the rig are data, validated and checked up front.

`collect --dry-run` resolves the protocol and the rig, prints the plan (positions, their commanded points, cycles)
and checks every pose the run would use: reach, joint ranges, torques with the payload, collisions, and that every
move fits the protocol's time limit. The protocol is a validated object (`protocols.schema`) and the checks are a
function (`orchestrator.rigs.check_rig`); a plan that cannot work is refused with a message that names the key and
the fix, before any device is touched.

    python examples/02_dry_run.py

Takes a few seconds (inverse kinematics and collision checks of every pose; nothing is simulated).
"""

from __future__ import annotations

from pydantic import ValidationError

from _common import SMALL_PROTOCOL, run
from orchestrator.rigs import RigConfigError, check_rig, load_rig_config
from protocols.schema import ProtocolError, describe_errors, load_protocol


def main() -> int:
    # 1. The verb, as typed: the plan of the paper's data set on the simulated rig, every pose checked.
    if run("collect", "--dry-run", "--positions", "9", "--cycles", "1000").returncode != 0:
        return 1

    # 2. The protocol is data: the examples' file, every key validated, the rest the paper's defaults.
    protocol = load_protocol(SMALL_PROTOCOL).with_overrides(positions=2, cycles=6)
    print(f"protocol {protocol.name!r}: {protocol.positions.count} positions x {protocol.positions.cycles_per_position}"
          f" cycles, fill target {protocol.fill.target_kg} kg, hold {protocol.hold.duration_s} s, viewpoints "
          f"{', '.join(protocol.camera.viewpoints)}")
    try:
        protocol.with_overrides(cycles=0)
    except ValidationError as e:   # what `collect --cycles 0` turns into exit 2 and this message
        print(f"refused: {describe_errors(e, 'cycles = 0')}")
    try:
        load_protocol(__file__)   # not TOML
    except ProtocolError as e:
        print(f"refused: {str(e).splitlines()[0]}")

    # 3. The rig check refuses a plan the rig cannot carry out, naming the fix.
    try:
        check_rig(load_rig_config("sim"), protocol.with_overrides(positions=12))
    except RigConfigError as e:
        print(f"refused before anything moved: {e}")
    else:
        print("a 12-position plan on a 9-point grid was accepted: that is a bug")
        return 1
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
