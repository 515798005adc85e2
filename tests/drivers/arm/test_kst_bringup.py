"""Bringing up a lab's arms: a KST app accepts its client only within 60 s of being started (MTS l.119-120) and has no
read timeout afterwards, so a lab rig's worker connects the arms first — waiting, if the rig file says so, for apps the
operator starts after collect asks — and only then solves its poses; the station frame comes from the rig file."""

import threading

import numpy as np
import pytest

from drivers.arm.kst_sim import KstEmulator
from drivers.errors import ConnectErrors
from drivers.rigs.lab import LabRigConfig, build_lab_rig, connect_arms, kst_arms


@pytest.fixture(scope="module")
def sim():
    from drivers.rigs.sim import build_sim_rig

    with build_sim_rig(seed=12) as r:
        yield r


def _free_port() -> int:
    import socket

    s = socket.create_server(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def _cfg(tmp_path, dump_port: int, camera_port: int, **arm) -> LabRigConfig:
    tty = tmp_path / "operator.txt"
    tty.write_text("\n")
    return LabRigConfig.model_validate({
        "dump_arm": {"backend": "kst", "host": "127.0.0.1", "port": dump_port, **arm},
        "camera_arm": {"backend": "kst", "host": "127.0.0.1", "port": camera_port, **arm},
        "camera": {"backend": "opencv", "source": str(tmp_path / "absent.avi"), "warmup_frames": 0},
        "logger": {"backend": "can", "interface": "virtual", "channel": "pspd-bringup-test", "sdo_timeout_s": 0.2},
        "operator": {"input": str(tty)},
    })


def test_a_lab_rig_connects_its_arms_before_it_solves_its_poses(sim, tmp_path, monkeypatch):
    import drivers.rigs.motion as motion

    emulators = [KstEmulator(arm, port=0, speed_factor=0.0).start() for arm in (sim.dump_arm, sim.camera_arm)]
    seen = []
    solve = motion.solve_poses

    def spy(description, models, max_payload_kg):
        seen.append([e.sessions for e in emulators])  # have both apps taken their client yet?
        return solve(description, models, max_payload_kg)

    monkeypatch.setattr(motion, "solve_poses", spy)
    try:
        with pytest.raises(ConnectErrors) as e:  # no camera, no amplifier: reported together, after the arms
            with build_lab_rig(_cfg(tmp_path, emulators[0].port, emulators[1].port)) as rig:
                rig.connect_all(timeout_s=1.0)
        assert set(e.value.errors) == {"camera", "logger"}
        assert seen == [[1, 1]]
        assert all(emu.received[-1] == "end" for emu in emulators)  # disconnected again, cleanly
    finally:
        for emu in emulators:
            emu.close()


def test_the_worker_waits_for_apps_started_after_it_asks(sim, tmp_path):
    ports = [_free_port(), _free_port()]
    cfg = _cfg(tmp_path, *ports, connect_wait_s=30.0, station_base_xyzabc=[100.0, 0.0, 0.0, 0.5, 0.0, 0.0])
    from drivers.rigs.motion import arm_models

    arms = kst_arms(cfg, arm_models(cfg.description))
    np.testing.assert_allclose(arms["dump"].station_base[:3, 3], [0.1, 0.0, 0.0])
    emulators = [KstEmulator(arm, port=port, speed_factor=0.0) for arm, port in zip((sim.dump_arm, sim.camera_arm),
                                                                                      ports)]
    said = []
    timers = [threading.Timer(0.3 * (k + 1), emu.start) for k, emu in enumerate(emulators)]
    try:
        for t in timers:
            t.start()
        errors = connect_arms(cfg, arms, connect_timeout_s=1.0, say=said.append)
        assert errors == {} and all(a.connected for a in arms.values())
        assert "start the KST app" in said[0]
    finally:
        for t in timers:
            t.join()
        for a in arms.values():
            a.disconnect()
        for emu in emulators:
            emu.close()
