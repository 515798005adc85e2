"""Rendering the shared world: what images look like (`RenderConfig`), which renderer draws them (TinyRenderer or
PyBullet's EGL plugin, chosen once per world when its client opens) and how (whole, or only where the pile changed).

`RenderMixin` is the rendering half of `drivers.sim.world.SimWorld`; it owns the renderer choice, the EGL plugin's
lifecycle and the views kept for incremental rendering, and reads the scene from the world (its client, the pile's
height field, body ids, the particle pool). The camera model is OpenCV's (z forward, x right, y down; pixel centres
at integers); `_view_matrix` and `_projection_matrix` turn it into OpenGL's matrices for PyBullet.
"""

from __future__ import annotations

import importlib.util
import json
import logging
import math
import os
import subprocess
import sys
import tempfile
from typing import Literal

import numpy as np
import pybullet as pb
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy.spatial.transform import Rotation

from drivers.sim.look import LookConfig
from drivers.types import Intrinsics, pinhole_from_vfov

log = logging.getLogger(__name__)

_VIEW_CACHE = 8                 # views kept for incremental rendering (a protocol has three)
_FULL_RENDER_FRACTION = 0.7     # a changed rectangle larger than this part of the image renders it all


class RenderConfig(BaseModel):
    """Look of rendered images. Randomisation (off by default) draws per image from the world's seeded render stream:
    light direction within `light_jitter_deg` of the nominal, material and box colour scaled by 1 ± `colour_jitter`,
    camera position jittered by N(0, `pose_jitter_m`) per axis and orientation by N(0, `pose_jitter_deg`).

    `renderer`: "tiny" (PyBullet's TinyRenderer on the CPU: the images every run so far holds), "egl" (PyBullet's
    EGL plugin, OpenGL on whatever EGL offers: Mesa's llvmpipe here; an error where it cannot run) or "auto" (EGL
    where it runs and draws, else TinyRenderer with one warning). EGL's shader ignores the ambient, diffuse, specular
    and shadow settings below and halves the pile's shading contrast (docs/sim-rig.md, Rendering), so "tiny" stays
    the default. `incremental` (TinyRenderer only, not with `randomise`): a view seen before is redrawn only where
    the pile changed, when nothing else moved; the same pixels but for ties at exact triangle edges (≤ 0.1 %), at
    about 0.4 of the cost.

    `look` (`[render.look]`, drivers.sim.look.LookConfig; off by default) is what varies between real photographs:
    light, exposure, white balance, noise, dust and pose errors, drawn per photograph by the camera from its own
    streams (docs/sim-rig.md, "How the photographs vary"). It and `randomise` are two models of the same thing: one
    at a time."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    renderer: Literal["tiny", "egl", "auto"] = "tiny"
    incremental: bool = True

    light_direction: tuple[float, float, float] = (0.4, -0.3, 1.0)
    ambient: float = Field(0.55, ge=0, le=1)
    diffuse: float = Field(0.45, ge=0, le=1)
    specular: float = Field(0.05, ge=0, le=1)
    shadow: bool = False
    box_rgb: tuple[float, float, float] = (0.78, 0.08, 0.07)
    table_rgb: tuple[float, float, float] = (0.55, 0.55, 0.58)
    bucket_rgb: tuple[float, float, float] = (0.92, 0.92, 0.90)
    bin_rgb: tuple[float, float, float] = (0.06, 0.06, 0.06)
    randomise: bool = False
    light_jitter_deg: float = Field(25.0, ge=0)
    colour_jitter: float = Field(0.08, ge=0, lt=1)
    pose_jitter_m: float = Field(0.003, ge=0)
    pose_jitter_deg: float = Field(0.5, ge=0)
    look: LookConfig = LookConfig()

    @model_validator(mode="after")
    def _one_variation_model(self):
        if self.randomise and self.look.enabled:
            raise ValueError("look: render.randomise and render.look both vary the photographs; use one "
                             "(look is the fuller model: set randomise = false)")
        return self


# ---------------------------------------------------------------------- the EGL renderer
# Facts behind this code (PyBullet 3.2.7's sources, checked here by experiment):
# - a renderer plugin becomes its client's only renderer when loaded (getCameraImage's `renderer` no longer picks
#   one in DIRECT mode), and it draws only the shapes created after it was loaded: so it is loaded right after
#   connecting, before any body;
# - where libEGL, a device or a context is missing, the plugin calls exit() inside the process: so it is first tried
#   in a child process;
# - the plugin never makes its own GL context current again after creating it: two live EGL clients in one process
#   draw each other's shapes (one showed the other's pile) and closing one crashes the other: one per process.
_EGL_PROBE = r"""
import json, sys
import numpy as np
import pybullet as pb
out = {"ok": False, "reason": None}
try:
    c = pb.connect(pb.DIRECT)
    if pb.loadPlugin(sys.argv[1], "_eglRendererPlugin", physicsClientId=c) < 0:
        out["reason"] = "the eglRenderer plugin did not load"
    else:
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[0.1] * 3, rgbaColor=[1, 0, 0, 1], physicsClientId=c)
        pb.createMultiBody(0, -1, vis, physicsClientId=c)
        img = pb.getCameraImage(64, 48, pb.computeViewMatrix([0, -1, 0.3], [0, 0, 0], [0, 0, 1]),
                                pb.computeProjectionMatrixFOV(40, 4 / 3, 0.1, 5), renderer=pb.ER_BULLET_HARDWARE_OPENGL,
                                flags=pb.ER_NO_SEGMENTATION_MASK, physicsClientId=c)
        px = np.reshape(img[2], (48, 64, 4))[24, 32, :3].astype(int)
        out["ok"] = bool(px[0] > 120 and px[1] < 60 and px[2] < 60)
        if not out["ok"]:
            out["reason"] = f"a check render did not show a red box (centre pixel {px.tolist()})"
except Exception as e:
    out["reason"] = f"{type(e).__name__}: {e}"
print("PSPD_EGL_PROBE " + json.dumps(out), flush=True)
"""
_egl_probed: dict | None = None       # the child's verdict, once per process
_egl_owner: list[int] = []            # id() of the one live EGL world in this process
_warned: set[str] = set()
_white_texture: str | None = None


def _egl_plugin_path() -> str | None:
    """The eglRenderer plugin shipped in PyBullet's wheel, or None."""
    spec = importlib.util.find_spec("eglRenderer")
    return spec.origin if spec is not None and spec.origin else None


def egl_status() -> dict:
    """Whether PyBullet's EGL renderer runs here: {"ok", "reason", "gl_renderer", "gl_version"}, tried once per
    process in a child process (a failing plugin would end this one) that loads it and draws a red box."""
    global _egl_probed
    if _egl_probed is not None:
        return _egl_probed
    path = _egl_plugin_path()
    if path is None:
        _egl_probed = {"ok": False, "reason": "PyBullet's eglRenderer plugin is not installed"}
        return _egl_probed
    try:
        p = subprocess.run([sys.executable, "-c", _EGL_PROBE, path], capture_output=True, text=True, timeout=120)
    except (OSError, subprocess.TimeoutExpired) as e:
        _egl_probed = {"ok": False, "reason": f"the EGL check did not finish: {e}"}
        return _egl_probed
    found = {}
    for line in p.stdout.splitlines():
        if line.startswith("PSPD_EGL_PROBE "):
            found.update(json.loads(line[len("PSPD_EGL_PROBE "):]))
        for key in ("GL_RENDERER", "GL_VERSION"):
            if line.startswith(key + "="):
                found[key.lower()] = line[len(key) + 1:].strip()
    if "ok" not in found:
        tail = (p.stderr.strip().splitlines() or [""])[-1]
        found.update(ok=False, reason=f"the EGL plugin ended its check process (exit {p.returncode}): {tail}")
    _egl_probed = found
    return found


def _warn_once(message: str) -> None:
    if message not in _warned:
        _warned.add(message)
        log.warning(message)


class _Quiet:
    """Silence C-level stdout and stderr for a block: the EGL plugin prints its device, GL strings and more."""

    def __enter__(self):
        import ctypes
        self._libc = ctypes.CDLL(None)
        sys.stdout.flush()
        sys.stderr.flush()
        self._libc.fflush(None)
        self._saved = [os.dup(1), os.dup(2)]
        null = os.open(os.devnull, os.O_WRONLY)
        os.dup2(null, 1)
        os.dup2(null, 2)
        os.close(null)
        return self

    def __exit__(self, *exc):
        self._libc.fflush(None)
        for fd, saved in zip((1, 2), self._saved):
            os.dup2(saved, fd)
            os.close(saved)


def _white_texture_path() -> str:
    """A 4 × 4 white PNG: under EGL a height field gets a checkered texture unless given another (a texture id of −1
    does not remove it there), and a white one leaves the body's colour as it is."""
    global _white_texture
    if _white_texture is None or not os.path.exists(_white_texture):
        import struct
        import zlib

        def chunk(kind: bytes, data: bytes) -> bytes:
            return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

        raw = b"".join(b"\x00" + b"\xff" * 12 for _ in range(4))   # rows of 12 bytes: GL's 4-byte row alignment
        png = (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", 4, 4, 8, 2, 0, 0, 0))
               + chunk(b"IDAT", zlib.compress(raw)) + chunk(b"IEND", b""))
        fd, path = tempfile.mkstemp(prefix="pspd-white-", suffix=".png")
        with os.fdopen(fd, "wb") as f:
            f.write(png)
        _white_texture = path
    return _white_texture


class RenderMixin:
    """SimWorld's images. Mixed into `SimWorld`, whose `__init__` sets the state used here: `render_config`,
    `_render_rng` (the seed's render stream), `renderer` and `renderer_detail` (what draws: "tiny" or "egl"),
    `render_stats` and `_view_cache`; the scene it draws is the world's (`_cid`, `pile`, `_hf_vert` and `_hf_sink_m`
    of the height field, `_box_o` and `_box_R`, the body ids, and the particle pool `_pool` / `_all_particles`)."""

    # ------------------------------------------------------------------ choosing the renderer
    def _open_client(self, gui: bool) -> None:
        """Connect, load the renderer `render.renderer` asks for before any body exists, build the scene; with EGL
        draw a check image, and under "auto" fall back to TinyRenderer (one warning) wherever EGL cannot be used."""
        want = self.render_config.renderer
        use_egl, why = False, None
        if want != "tiny":
            status = egl_status()
            use_egl, why = bool(status["ok"]), status.get("reason")
            if use_egl and _egl_owner:
                use_egl, why = False, "another world in this process renders with EGL (one GL context per process)"
        while True:
            if want == "egl" and not use_egl:
                raise RuntimeError(f"render.renderer = 'egl' cannot be used here: {why}")
            self._build_client(gui, use_egl)
            if not use_egl or self._egl_draws():
                break
            why = "a check render of the box drew nothing"
            self.close()
            use_egl = False
        if want == "auto" and not use_egl:
            _warn_once(f"render.renderer = 'auto': rendering with TinyRenderer, since EGL cannot be used ({why})")

    def _load_egl(self) -> None:
        """Make the EGL plugin this new client's renderer; called by `_build_client` before any body is made."""
        c = self._cid
        with _Quiet():
            loaded = pb.loadPlugin(_egl_plugin_path(), "_eglRendererPlugin", physicsClientId=c) >= 0
        if loaded:
            _egl_owner.append(id(self))
            # First of all textures: the plugin hands its own texture index to its GL renderer, whose ids count
            # from its first texture too, so the two agree only for textures loaded before any body.
            self._egl_white = pb.loadTexture(_white_texture_path(), physicsClientId=c)
            status = egl_status()
            self.renderer = "egl"
            self.renderer_detail = "EGL: " + ", ".join(
                str(status[k]) for k in ("gl_renderer", "gl_version") if status.get(k)) or "EGL"

    def _disconnect(self) -> None:
        """End the client (the EGL plugin prints as it goes, so quietly) and free this process's EGL context."""
        egl = self.renderer == "egl"
        try:
            if egl:
                with _Quiet():
                    pb.disconnect(physicsClientId=self._cid)
            else:
                pb.disconnect(physicsClientId=self._cid)
        except pb.error:
            pass
        self._cid = -1
        if id(self) in _egl_owner:
            _egl_owner.remove(id(self))

    def _egl_draws(self) -> bool:
        """A 64 × 48 image of the box from above has the box in it (depth below the far plane in most pixels)."""
        if self.renderer != "egl":
            return False
        box = self.rig.box
        cam = look_at(self._box_pose_world([box.length_m / 2, box.width_m / 2, 0.6]),
                      self._box_pose_world([box.length_m / 2, box.width_m / 2, 0.0]), up_world=self._box_R[:, 1])
        _, depth = self._render_egl(cam, pinhole_from_vfov(64, 48, 58.0), 0.05, 3.0, self.render_config)
        return float((depth < 1.0).mean()) > 0.5

    # ------------------------------------------------------------------ drawing
    def render(self, camera_pose_world_4x4: np.ndarray, intrinsics: Intrinsics, near: float = 0.05,
               far: float = 3.0, light_direction=None, diffuse: float | None = None) -> np.ndarray:
        """RGB uint8 (h, w, 3) image from a pinhole camera at `camera_pose_world_4x4` (OpenCV optical frame: z
        forward, x right, y down) with `intrinsics`, by this world's renderer (`renderer`). `light_direction` and
        `diffuse` replace the render config's key light for this image (the camera's look); EGL ignores
        `diffuse`."""
        rc = self.render_config
        T = np.asarray(camera_pose_world_4x4, dtype=float).copy()
        light = np.asarray(rc.light_direction if light_direction is None else light_direction, dtype=float)
        diffuse = rc.diffuse if diffuse is None else float(diffuse)
        if rc.randomise:
            rng = self._render_rng
            T[:3, 3] += rng.normal(0, rc.pose_jitter_m, 3)
            T[:3, :3] = Rotation.from_rotvec(rng.normal(0, math.radians(rc.pose_jitter_deg), 3)).as_matrix() @ T[:3, :3]
            light = Rotation.from_rotvec(rng.normal(0, math.radians(rc.light_jitter_deg) / 2, 3)).apply(light)
            self._recolour(rng)
        if self.renderer == "egl":
            return self._render_egl(T, intrinsics, near, far, rc, light)[0]
        if self.renders_incrementally:
            return self._render_incremental(T, intrinsics, near, far, light, diffuse)
        return self._render_tiny(T, intrinsics, near, far, light, diffuse)

    def _render_tiny(self, T: np.ndarray, k: Intrinsics, near: float, far: float, light: np.ndarray,
                     diffuse: float) -> np.ndarray:
        rc = self.render_config
        img = pb.getCameraImage(k.width, k.height, viewMatrix=_view_matrix(T),
                                projectionMatrix=_projection_matrix(k, near, far),
                                renderer=pb.ER_TINY_RENDERER, lightDirection=light.tolist(),
                                lightAmbientCoeff=rc.ambient, lightDiffuseCoeff=diffuse,
                                lightSpecularCoeff=rc.specular, shadow=int(rc.shadow),
                                flags=pb.ER_NO_SEGMENTATION_MASK, physicsClientId=self._cid)[2]
        rgba = np.asarray(img, dtype=np.uint8).reshape(k.height, k.width, 4)
        return np.ascontiguousarray(rgba[:, :, :3])

    def _render_incremental(self, T: np.ndarray, k: Intrinsics, near: float, far: float,
                            light: np.ndarray, diffuse: float) -> np.ndarray:
        """TinyRenderer, redrawing only the rectangle the pile changed in since this view was last drawn.

        A view (camera pose, intrinsics, clip planes, light; exactly equal) is kept with its image, the height field
        it showed and the scene's signature (`_scene_signature`). When the signature is unchanged, every pixel
        outside the image of the changed part of the height field shows what it showed before (no shadows, flat
        shading per triangle, nothing else moved), so only the rectangle around that part is rendered, with the
        same camera and the principal point moved by the rectangle's corner, and pasted in. Anything else (a new
        view, a body moved, a dump in flight) renders the whole image."""
        key = (T.tobytes(), k.width, k.height, k.fx, k.fy, k.cx, k.cy, float(near), float(far), light.tobytes(),
               diffuse)
        sig = self._scene_signature()
        cached = self._view_cache.pop(key, None)
        rect = None
        if cached is not None and sig is not None and cached[2] == sig:
            rect = self._changed_rect(cached[1], T, k, near)
        if rect is None:
            img = self._render_tiny(T, k, near, far, light, diffuse)
        else:
            img = cached[0].copy()
            x0, y0, x1, y1 = rect
            if x1 > x0 and y1 > y0:
                sub = Intrinsics(width=x1 - x0, height=y1 - y0, fx=k.fx, fy=k.fy, cx=k.cx - x0, cy=k.cy - y0)
                img[y0:y1, x0:x1] = self._render_tiny(T, sub, near, far, light, diffuse)
            self.render_stats["partial"] += 1
            self.render_stats["partial_px"] += (x1 - x0) * (y1 - y0)
        if rect is None:
            self.render_stats["full"] += 1
        if sig is not None:
            self._view_cache[key] = (img, self._hf_vert.copy(), sig)
            while len(self._view_cache) > _VIEW_CACHE:
                self._view_cache.pop(next(iter(self._view_cache)))
        return img.copy()

    def _scene_signature(self) -> tuple | None:
        """Base poses and joint positions of every body but the pooled particles (parked out of every view), or None
        while any particle is out of the pool (a dump in flight)."""
        c = self._cid
        if sum(len(v) for v in self._pool.values()) != len(self._all_particles):
            return None
        parts = set(self._all_particles)
        out = []
        for i in range(pb.getNumBodies(physicsClientId=c)):
            b = pb.getBodyUniqueId(i, physicsClientId=c)
            if b in parts:
                continue
            pos, orn = pb.getBasePositionAndOrientation(b, physicsClientId=c)
            n = pb.getNumJoints(b, physicsClientId=c)
            q = tuple(j[0] for j in pb.getJointStates(b, range(n), physicsClientId=c)) if n else ()
            out.append((b, pos, orn, q))
        return tuple(out)

    def _changed_rect(self, old_vert: np.ndarray, T: np.ndarray, k: Intrinsics,
                      near: float) -> tuple[int, int, int, int] | None:
        """Pixel rectangle (x0, y0, x1, y1), end exclusive, that holds the image of every height-field triangle
        that differs from `old_vert` (old and new shapes); None for the whole image (a corner behind the near plane,
        or a rectangle so large that a full render costs no more)."""
        new = self._hf_vert
        changed = old_vert != new
        if not changed.any():
            return (0, 0, 0, 0)
        js, is_ = np.nonzero(changed)
        pile = self.pile
        # A triangle touching a changed vertex lies in the cells around it: one ring of cells, one more for margin.
        i0, i1 = max(0, is_.min() - 2), min(pile.nx, is_.max() + 2)
        j0, j1 = max(0, js.min() - 2), min(pile.ny, js.max() + 2)
        win = np.s_[j0:j1 + 1, i0:i1 + 1]
        z0 = float(min(old_vert[win].min(), new[win].min())) - self._hf_sink_m - 0.002
        z1 = float(max(old_vert[win].max(), new[win].max())) - self._hf_sink_m + 0.002
        corners = np.array([[x, y, z] for x in (i0 * pile.dx, i1 * pile.dx) for y in (j0 * pile.dy, j1 * pile.dy)
                            for z in (z0, z1)])
        pc = (self._box_o + corners @ self._box_R.T - T[:3, 3]) @ T[:3, :3]
        if np.any(pc[:, 2] <= near):
            return None
        u = k.fx * pc[:, 0] / pc[:, 2] + k.cx
        v = k.fy * pc[:, 1] / pc[:, 2] + k.cy
        x0, x1 = max(0, int(math.floor(u.min())) - 2), min(k.width, int(math.ceil(u.max())) + 3)
        y0, y1 = max(0, int(math.floor(v.min())) - 2), min(k.height, int(math.ceil(v.max())) + 3)
        if x1 <= x0 or y1 <= y0:
            return (0, 0, 0, 0)
        if (x1 - x0) * (y1 - y0) > _FULL_RENDER_FRACTION * k.width * k.height:
            return None
        return x0, y0, x1, y1

    def _render_egl(self, T: np.ndarray, k: Intrinsics, near: float, far: float, rc: RenderConfig,
                    light: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """RGB and depth by the EGL plugin. Its shader uses the light direction only (as a point light's position
        too); ambient, diffuse, specular and shadow are ignored. Where nothing was drawn (depth 1) the pixel is
        made white, TinyRenderer's background, instead of the plugin's fixed clear colour."""
        light = np.asarray(rc.light_direction, dtype=float) if light is None else light
        with _Quiet():
            img = pb.getCameraImage(k.width, k.height, viewMatrix=_view_matrix(T),
                                    projectionMatrix=_projection_matrix(k, near, far),
                                    renderer=pb.ER_BULLET_HARDWARE_OPENGL, lightDirection=light.tolist(),
                                    flags=pb.ER_NO_SEGMENTATION_MASK, physicsClientId=self._cid)
        rgb = np.asarray(img[2], dtype=np.uint8).reshape(k.height, k.width, 4)[:, :, :3].copy()
        depth = np.asarray(img[3], dtype=np.float32).reshape(k.height, k.width)
        rgb[depth >= 1.0] = 255
        return rgb, depth

    def _recolour(self, rng: np.random.Generator) -> None:
        rc, c = self.render_config, self._cid
        jit = rc.colour_jitter

        def j(rgb):
            return [float(x) for x in np.clip(np.asarray(rgb) * (1 + rng.uniform(-jit, jit)), 0, 1)] + [1.0]

        pb.changeVisualShape(self.pile_body, -1, rgbaColor=j(self._pile_rgb()), physicsClientId=c)
        pb.changeVisualShape(self.bin_material_body, -1, rgbaColor=j(self._pile_rgb()), physicsClientId=c)
        pb.changeVisualShape(self.box_body, -1, rgbaColor=j(rc.box_rgb), physicsClientId=c)

    def forget_renders(self) -> None:
        """Drop the views kept for incremental rendering: call after changing what images show other than by poses,
        joints and the pile (a colour, a texture, a light), which the kept views cannot see."""
        self._view_cache.clear()

    @property
    def renders_incrementally(self) -> bool:
        """`render.incremental` in effect: TinyRenderer without randomisation and without a look that moves the light
        or the pose between photographs (jittered poses never repeat)."""
        rc = self.render_config
        return rc.incremental and self.renderer == "tiny" and not rc.randomise and not rc.look.moves_view




def _view_matrix(T_cam_world: np.ndarray) -> list[float]:
    """OpenGL view matrix (column-major 16) of an OpenCV camera pose: the GL camera looks along −z with y up, so its
    frame is the OpenCV one turned half a turn about x; the view matrix is the inverse of that pose."""
    gl = T_cam_world @ np.diag([1.0, -1.0, -1.0, 1.0])
    view = np.linalg.inv(gl)
    return view.T.ravel().tolist()


def _projection_matrix(k: Intrinsics, near: float, far: float) -> list[float]:
    """OpenGL projection (column-major 16) reproducing pinhole `k`: pixel u = fx·x/z + cx with OpenCV's pixel centres
    at integers, i.e. NDC x = 2(u + ½)/w − 1; rows count down from the top, NDC y up."""
    w, h = k.width, k.height
    P = np.zeros((4, 4))
    P[0, 0] = 2 * k.fx / w
    P[0, 2] = 1 - 2 * (k.cx + 0.5) / w
    P[1, 1] = 2 * k.fy / h
    P[1, 2] = 2 * (k.cy + 0.5) / h - 1
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2 * far * near / (far - near)
    P[3, 2] = -1.0
    return P.T.ravel().tolist()


def look_at(eye_world, target_world, up_world=(0.0, 0.0, 1.0)) -> np.ndarray:
    """4 × 4 OpenCV camera pose (z towards the target, x right, y down in the image) at `eye_world`."""
    eye, target = np.asarray(eye_world, dtype=float), np.asarray(target_world, dtype=float)
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up_world, dtype=float))
    if np.linalg.norm(x) < 1e-9:
        x = np.cross(z, [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, y, z])
    T[:3, 3] = eye
    return T


__all__ = ["RenderConfig", "RenderMixin", "egl_status", "look_at"]
