"""Arm + tool URDFs that PyBullet and Pinocchio both load from the same file.

The bare arm (the project's iiwa14.urdf or an example-robot-data arm) is composed with a tool fragment built from the
rig's geometry and written once to a cache file named by a hash of its content, so the file is deterministic, never
stale, and safe to write from several processes at once (atomic rename). Mesh paths are made absolute and every link
gets an explicit inertial: PyBullet assumes 1 kg for a link without one, Pinocchio assumes 0, and the engines must
agree.
"""

from __future__ import annotations

import hashlib
import importlib.metadata
import math
import os
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from drivers.description import BucketGeometry, CameraGeometry

ASSETS = Path(__file__).resolve().parent.parent / "assets"

# Camera body with its mount: KUKA-independent estimate for a USB camera on a printed bracket (kg).
CAMERA_MASS_KG = 0.20


@dataclass(frozen=True)
class ArmSpec:
    """Where a bare arm's URDF lives and which link is its flange (the tool mounting face, z out of the flange)."""

    name: str
    urdf_relpath: str
    flange_link: str
    source: str  # "assets" (this project) or "example-robot-data"

    def urdf_path(self) -> Path:
        if self.source == "assets":
            return ASSETS / self.urdf_relpath
        return example_robot_data_dir() / self.urdf_relpath


ARM_SPECS: dict[str, ArmSpec] = {
    "iiwa14": ArmSpec("iiwa14", "iiwa14.urdf", "flange", "assets"),
    # panda_link8 is the flange; the hand and fingers below it are stripped so the rig's tool replaces them.
    "panda": ArmSpec("panda", "robots/panda_description/urdf/panda.urdf", "panda_link8", "example-robot-data"),
    "ur5": ArmSpec("ur5", "robots/ur_description/urdf/ur5_robot.urdf", "tool0", "example-robot-data"),
}


@cache
def example_robot_data_dir() -> Path:
    """The installed example-robot-data share folder (version 6 ships files only, no Python module)."""
    dist = importlib.metadata.distribution("example-robot-data")
    for f in dist.files or ():
        parts = Path(str(f)).parts
        if "example-robot-data" in parts and "robots" in parts:
            i = parts.index("example-robot-data")
            return Path(str(dist.locate_file(Path(*parts[: i + 1])))).resolve()
    raise FileNotFoundError("example-robot-data is installed but has no robots/ folder")


def cache_dir() -> Path:
    """Where composed URDFs go: $PSPD_URDF_CACHE, else a per-user folder in the system temp dir."""
    user = f"-{os.getuid()}" if hasattr(os, "getuid") else ""
    return Path(os.environ.get("PSPD_URDF_CACHE", Path(tempfile.gettempdir()) / f"pspd-lab-urdf{user}"))


def _f(x: float) -> str:
    return f"{x:.15g}"


def _box_inertia(m: float, sx: float, sy: float, sz: float) -> tuple[float, float, float]:
    return m * (sy * sy + sz * sz) / 12.0, m * (sx * sx + sz * sz) / 12.0, m * (sx * sx + sy * sy) / 12.0


def _part(tag: str, xyz, size, material: str | None = None) -> str:
    mat = f'<material name="{material}"/>' if material else ""
    return (f'<{tag}><origin xyz="{_f(xyz[0])} {_f(xyz[1])} {_f(xyz[2])}" rpy="0 0 0"/>'
            f'<geometry><box size="{_f(size[0])} {_f(size[1])} {_f(size[2])}"/></geometry>{mat}</{tag}>')


def _link(name: str, mass: float, com, inertia, boxes, material: str) -> str:
    ixx, iyy, izz = inertia
    parts = "".join(_part("visual", xyz, size, material) + _part("collision", xyz, size) for xyz, size in boxes)
    return (f'<link name="{name}"><inertial><origin xyz="{_f(com[0])} {_f(com[1])} {_f(com[2])}" rpy="0 0 0"/>'
            f'<mass value="{_f(mass)}"/><inertia ixx="{_f(ixx)}" ixy="0" ixz="0" iyy="{_f(iyy)}" iyz="0" '
            f'izz="{_f(izz)}"/></inertial>{parts}</link>')


def bucket_fragment(flange: str, b: BucketGeometry) -> str:
    """The bucket: link `bucket` whose frame is the centre of the opening, z out of it, x towards the pouring lip.

    The flange axis is the bucket's y axis (the bracket holds the side wall), so turning the last joint tips the bucket
    about its own y axis through the opening centre: a pure wrist roll pours. The opening sits `standoff_m` along the
    flange z axis, hence origin (0, 0, standoff) and a +90° roll about x (flange z → bucket y, flange y → bucket -z).
    Walls (boxes) surround the inner length × width × depth; the mass sits at the shell's centroid.
    """
    L, W, D, t = b.length_m, b.width_m, b.depth_m, b.wall_m
    boxes = [
        ((0.0, 0.0, -D - t / 2), (L + 2 * t, W + 2 * t, t)),  # floor
        ((L / 2 + t / 2, 0.0, -D / 2), (t, W + 2 * t, D)),  # lip wall
        ((-L / 2 - t / 2, 0.0, -D / 2), (t, W + 2 * t, D)),  # back wall
        ((0.0, W / 2 + t / 2, -D / 2), (L, t, D)),  # far side wall
        ((0.0, -W / 2 - t / 2, -D / 2), (L, t, D)),  # side wall on the flange
    ]
    gap = b.standoff_m - W / 2 - t  # flange face to the near side wall
    if gap > 1e-4:
        boxes.append(((0.0, -W / 2 - t - gap / 2, -0.25 * D), (0.5 * L, gap, 0.5 * D)))  # bracket
    com = (0.0, 0.0, -0.55 * D)
    inertia = _box_inertia(b.mass_kg, L + 2 * t, W + 2 * t, D + t)
    return (f'<joint name="{flange}_bucket" type="fixed"><parent link="{flange}"/><child link="bucket"/>'
            f'<origin xyz="0 0 {_f(b.standoff_m)}" rpy="{_f(math.pi / 2)} 0 0"/></joint>'
            + _link("bucket", b.mass_kg, com, inertia, boxes, "bucket_white"))


def camera_fragment(flange: str, c: CameraGeometry) -> str:
    """The camera: link `camera` at the optical centre, OpenCV axes (z along the optical axis out of the lens, x right,
    y down), which are the flange axes moved `standoff_m` along flange z. The housing fills the standoff behind the
    lens."""
    depth = max(c.standoff_m, 0.01)
    boxes = [((0.0, 0.0, -depth / 2), (0.09, 0.04, depth))]
    inertia = _box_inertia(CAMERA_MASS_KG, 0.09, 0.04, depth)
    return (f'<joint name="{flange}_camera" type="fixed"><parent link="{flange}"/><child link="camera"/>'
            f'<origin xyz="0 0 {_f(c.standoff_m)}" rpy="0 0 0"/></joint>'
            + _link("camera", CAMERA_MASS_KG, (0.0, 0.0, -depth / 2), inertia, boxes, "camera_black"))


TOOL_FRAMES = {"bucket": "bucket", "camera": "camera", "none": None}
_MATERIALS = {"bucket_white": "0.92 0.92 0.88 1", "camera_black": "0.1 0.1 0.12 1"}


def _resolve_mesh(filename: str, urdf_dir: Path) -> str:
    if filename.startswith("package://"):
        pkg, _, rest = filename[len("package://"):].partition("/")
        if pkg != "example-robot-data":
            raise ValueError(f"cannot resolve mesh package '{pkg}' in {filename}")
        return str(example_robot_data_dir() / rest)
    if filename.startswith("file://"):
        filename = filename[len("file://"):]
    p = Path(filename)
    return str(p if p.is_absolute() else (urdf_dir / p).resolve())


def _strip_below(root: ET.Element, link: str) -> None:
    """Remove every link and joint downstream of `link` (e.g. the Panda hand), keeping `link` itself, and the
    transmissions (ROS control metadata that may name the removed joints; neither engine uses them)."""
    joints = root.findall("joint")
    children: dict[str, list[ET.Element]] = {}
    for j in joints:
        children.setdefault(j.find("parent").get("link"), []).append(j)
    doomed_links: set[str] = set()
    stack = [link]
    while stack:
        for j in children.get(stack.pop(), []):
            child = j.find("child").get("link")
            root.remove(j)
            doomed_links.add(child)
            stack.append(child)
    for el in root.findall("link"):
        if el.get("name") in doomed_links:
            root.remove(el)
    for el in list(root):
        if el.tag == "transmission":
            root.remove(el)


def compose_xml(spec: ArmSpec, tool: str, bucket: BucketGeometry, camera: CameraGeometry) -> str:
    """The composed URDF text: the bare arm cut at its flange, plus the tool fragment."""
    if tool not in TOOL_FRAMES:
        raise ValueError(f"unknown tool '{tool}', expected one of {sorted(TOOL_FRAMES)}")
    src = spec.urdf_path()
    root = ET.parse(src).getroot()
    if root.find(f"link[@name='{spec.flange_link}']") is None:
        raise ValueError(f"{src}: no flange link '{spec.flange_link}'")
    _strip_below(root, spec.flange_link)
    for mesh in root.iter("mesh"):
        mesh.set("filename", _resolve_mesh(mesh.get("filename"), src.parent))
    for link in root.findall("link"):
        if link.find("inertial") is None:
            inertial = ET.fromstring('<inertial><mass value="0"/>'
                                     '<inertia ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"/></inertial>')
            link.insert(0, inertial)
    if tool != "none":
        frag = bucket_fragment(spec.flange_link, bucket) if tool == "bucket" else camera_fragment(spec.flange_link,
                                                                                                  camera)
        for name, rgba in _MATERIALS.items():
            root.insert(0, ET.fromstring(f'<material name="{name}"><color rgba="{rgba}"/></material>'))
        for el in ET.fromstring(f"<r>{frag}</r>"):
            root.append(el)
    root.set("name", f"{root.get('name', spec.name)}_{tool}")
    ET.indent(root)
    return '<?xml version="1.0"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def composed_urdf(spec: ArmSpec, tool: str, bucket: BucketGeometry, camera: CameraGeometry) -> Path:
    """Write (once) and return the composed file; its name carries a hash of the content."""
    text = compose_xml(spec, tool, bucket, camera)
    digest = hashlib.sha256(text.encode()).hexdigest()[:16]
    out = cache_dir() / f"{spec.name}_{tool}_{digest}.urdf"
    if out.exists() and out.read_text() == text:
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=out.parent, suffix=".tmp")
    with os.fdopen(fd, "w") as f:
        f.write(text)
    os.replace(tmp, out)
    return out
