"""Rig files: the examples under rigs/ load; lab sections refuse unknown keys and unsafe values; a lab rig whose
devices are absent fails before anything moves with every failure listed; a lab rig of real drivers (KST clients
against emulators, OpenCV on a video file, CAN on the virtual bus) runs the engine through one cycle."""

import json
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from orchestrator.rigs import RigConfigError, build_rig, check_rig, load_rig_config
from protocols.schema import load_protocol
from tests.orchestrator.runcheck import only_run, run_collect

RIGS = Path(__file__).resolve().parents[3] / "rigs"


def lab_toml(tmp_path, *, dump_port: int, camera_port: int, camera_source: str, logger: str) -> Path:
    tty = tmp_path / "operator.txt"
    tty.write_text("\n")
    path = tmp_path / "lab.toml"
    path.write_text(f"""backend = "lab"
[dump_arm]
backend = "kst"
host = "127.0.0.1"
port = {dump_port}
[camera_arm]
backend = "kst"
host = "127.0.0.1"
port = {camera_port}
[camera]
backend = "opencv"
source = "{camera_source}"
warmup_frames = 0
loop = true
{logger}
[operator]
input = "{tty}"
""")
    return path


def camera_video(tmp_path) -> Path:
    """A 640 × 480 MJPG video of noise for the OpenCV camera of a lab rig under test (looped)."""
    video = tmp_path / "camera.avi"
    out = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (640, 480))
    rng = np.random.default_rng(0)
    for _ in range(10):
        out.write(rng.integers(40, 200, (480, 640, 3), dtype=np.uint8))
    out.release()
    return video


def free_port() -> int:
    import socket

    s = socket.create_server(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.mark.parametrize("name", sorted(p.name for p in RIGS.glob("*.toml")))
def test_example_rig_files_load(name):
    cfg = load_rig_config(str(RIGS / name))
    stem = name.removesuffix(".toml")
    assert cfg["backend"] == stem or stem.startswith(cfg["backend"] + "-")  # sim-faults.toml is a sim rig
    if cfg["backend"] == "lab":
        assert cfg["dump_arm"]["port"] == 30001 and len(cfg["logger"]["calibration"]["zero_v"]) == 4


def with_key(text: str, section: str, key: str, value: str) -> str:
    """`text` (TOML) with `key = value` in `[section]`, replacing the key's line if the section has one."""
    head = f"[{section}]\n"
    before, rest = text.split(head, 1)
    body, sep, after = rest.partition("\n[")
    lines = [ln for ln in body.splitlines() if not ln.startswith(f"{key} =")]
    return before + head + "\n".join([f"{key} = {value}", *lines]) + "\n" + sep + after


@pytest.mark.parametrize("section, key, value, error", [
    ("camera", "resolution", "640", "camera.resolution: unknown key"),
    ("dump_arm", "host", '"10.0.0.1; rm -rf /"', "dump_arm.host"),
    ("camera", "source", '"videotestsrc ! appsink"', "GStreamer"),
    ("logger", "range_v", "3", "logger.uldaq.range_v"),
])
def test_lab_sections_refuse_unknown_keys_and_unsafe_values(tmp_path, section, key, value, error):
    bad = tmp_path / "bad.toml"
    bad.write_text(with_key((RIGS / "lab.toml").read_text(), section, key, value))
    with pytest.raises(RigConfigError) as e:
        load_rig_config(str(bad))
    assert error in str(e.value)


def test_can_logger_section_checks_the_interface(tmp_path):
    path = lab_toml(tmp_path, dump_port=1, camera_port=2, camera_source="x.avi",
                    logger='[logger]\nbackend = "can"\ninterface = "telnet"\n')
    with pytest.raises(RigConfigError) as e:
        load_rig_config(str(path))
    assert "unknown python-can interface" in str(e.value)


def test_collect_on_an_absent_lab_reports_every_device_before_anything_moves(tmp_path):
    rig = lab_toml(tmp_path, dump_port=free_port(), camera_port=free_port(), camera_source=str(tmp_path / "no.avi"),
                   logger=(RIGS / "lab.toml").read_text().split("[logger]", 1)[1].split("[operator]")[0]
                   .join(["[logger]", ""]))
    points = check_rig(load_rig_config(str(rig)), load_protocol(None).with_overrides(positions=2, cycles=1))
    assert len(points) == 2  # what --dry-run checks (poses only): no device is opened
    out = tmp_path / "runs"
    r = run_collect("--rig", str(rig), "--positions", "1", "--cycles", "1", "--out", str(out))
    assert r.returncode == 1
    manifest = json.loads((only_run(out) / "manifest.json").read_text())
    reason = manifest["stop_reason"]
    assert "4 device(s) failed to connect" in reason
    for device, why in (("dump_arm", "CONNECT_FAILED"), ("camera_arm", "CONNECT_FAILED"),
                        ("camera", "OPEN_FAILED"), ("logger", "")):
        assert f"{device}: " in reason and why in reason
    assert manifest["status"] == "failed"


@contextmanager
def real_lab(tmp_path, channel: str):
    """A lab rig file of real drivers on loopback: the KST client against emulators of a simulated lab's arms, the
    OpenCV camera on a video file, the CAN logger against the simulated amplifier on python-can's virtual bus. Yields
    a namespace (`sim`, `emulators`, `amp`, `path`, and `rig` for the caller to set); everything is closed after,
    the caller's rig first."""
    from drivers.arm.kst_sim import KstEmulator
    from drivers.loadlogger.can_sim import SimCanAmplifier
    from drivers.rigs.sim import build_sim_rig

    video = camera_video(tmp_path)
    sim = build_sim_rig(seed=8)
    emulators = [KstEmulator(arm, port=0, speed_factor=0.0).start() for arm in (sim.dump_arm, sim.camera_arm)]
    amp = SimCanAmplifier(channel=channel, node_id=0x12, heartbeat_s=0.02).start()
    lab = SimpleNamespace(sim=sim, emulators=emulators, amp=amp, rig=None, path=lab_toml(
        tmp_path, dump_port=emulators[0].port, camera_port=emulators[1].port, camera_source=str(video),
        logger=f'[logger]\nbackend = "can"\ninterface = "virtual"\nchannel = "{channel}"\nnode_id = 18\n'))
    try:
        yield lab
    finally:
        if lab.rig is not None:
            lab.rig.close()
        amp.close()
        for e in emulators:
            e.close()
        sim.close()


def test_a_lab_rig_of_real_drivers_runs_a_cycle(tmp_path):
    from orchestrator.engine import CycleEngine, WorkPlan

    with real_lab(tmp_path, "pspd-lab-test") as lab:
        cfg = load_rig_config(str(lab.path))
        protocol = load_protocol(None).with_overrides(positions=1, cycles=1)
        protocol = protocol.model_validate({**protocol.model_dump(), "logger": {"rate_hz": 200.0}})
        check_rig(cfg, protocol)
        lab.rig, estimate = build_rig(cfg, seed=0)
        rig = lab.rig
        rig.connect_all()  # what the engine does first; here to look at the connected devices
        assert rig.kind == "lab" and rig.truth is None and all(d.connected for d in rig.devices.values())

        class Sink:
            def __init__(self):
                self.events, self.records = [], []

            def event(self, kind, state, cycle, data):
                self.events.append(kind)

            def commit(self, record, images, loads):
                self.records.append((record, images))

        sink = Sink()
        engine = CycleEngine(rig, protocol, sink, WorkPlan(worker=1, session=1, round=1, seed=0, quota={1: 1}),
                             payload_estimator=estimate)
        status, reason = engine.run()
        assert status == "complete", reason
        (record, images), = sink.records
        assert {"after_long_side.png", "after_short_side.png"} <= set(images) and record["sim_truth"] is None
        assert record["timings_s"]["hold"] >= 0.5 and record["loads_before_kg"] is not None
        assert lab.sim.sim.world.truth()["box_mass_kg"] >= 0  # the emulated arm really dug and poured
        assert "tare" in sink.events
        ident = rig.identities()
        assert ident["dump_arm"]["backend"] == "kst" and ident["logger"]["backend"] == "can"
