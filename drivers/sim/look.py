"""What varies between real photographs, for the simulated camera: `LookConfig` (`[render.look]` of a rig file) and
`Look`, which draws each photograph's variation and develops the rendered image as a camera would.

A rendered image is taken as what an ideal camera shows at its nominal exposure, white balance and pose. `Look`
changes it the ways a real USB camera on a robot arm does between shots (docs/sim-rig.md, "How the photographs
vary"):

- the scene: the key light's direction (uniform within a cone about `render.light_direction`) and intensity (the
  diffuse coefficient scaled by 1 ± x); these are rendered, so they cost a whole render per photograph;
- the pose the image is rendered from: a mounting error drawn once per rig (hand-eye calibration is never exact;
  constant over a run, as the same camera stays on the same flange) and a small jitter per photograph
  (repeatability, vibration at the shutter), both in the camera's own frame; the frame's recorded pose stays the
  commanded one, as on a real rig, which only knows what it commanded;
- the camera: exposure error (EV stops), white balance error along the colour temperature axis (mired) and the
  green-magenta tint axis, which together set the three channel gains; dust on the lens (soft, out-of-focus spots,
  fixed for the rig); sensor noise (shot noise, Poisson in the photo-electrons, plus Gaussian read noise) at a
  12-bit ADC that clips at full scale, then the camera's 8-bit response (sRGB, as UVC cameras send, or linear).

Randomness: `Look` draws nothing from the world's streams (particles, digs, `render.randomise`), so turning it on
changes no pile, mass or load. Per rig: `default_rng([seed, 4, crc32(name)])`; per photograph n:
`default_rng([seed, 5, crc32(name), n])`, every parameter drawn in a fixed order whatever is enabled, then the
noise. The same seed gives the same images.

Cost: the channel gains, clipping, noise and response are folded into one 3 × 256 × 256 table per photograph
(channel, rendered level, noise quantile → output level), so an image costs one random byte and one table look-up
per pixel and channel.
"""

from __future__ import annotations

import math
import zlib
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy.spatial.transform import Rotation
from scipy.special import ndtri

PresetName = Literal["none", "camera", "lab"]

_ADC_MAX = 4095                          # a 12-bit ADC
_WIEN_C2_M_K = 1.4388e-2                 # second radiation constant c2 = h c / k_B
_CHANNEL_NM = (610.0, 545.0, 465.0)      # effective wavelengths of a Bayer sensor's R, G, B

# Each preset is a set of values under the keys a rig file gives; keys given beside `preset` override it.
PRESETS: dict[str, dict] = {
    "none": {},
    # What the camera adds under a fixed light: keeps incremental rendering (the view only moves with the arm).
    "camera": {"exposure_ev": 0.5, "white_balance_mired": 15.0, "tint": 0.03, "noise": True, "dust_spots": 6,
               "pose_offset_mm": 2.0, "pose_offset_deg": 0.3},
    # The camera's variation plus a light that moves and dims between shots and a pose jitter per photograph.
    "lab": {"exposure_ev": 0.5, "white_balance_mired": 15.0, "tint": 0.03, "noise": True, "dust_spots": 6,
            "pose_offset_mm": 2.0, "pose_offset_deg": 0.3, "pose_jitter_mm": 0.3, "pose_jitter_deg": 0.05,
            "light_cone_deg": 20.0, "light_intensity": 0.2},
}


class LookConfig(BaseModel):
    """How photographs vary (`[render.look]`). `preset` ("none", the default: today's images, bit for bit;
    "camera"; "lab") fills the keys not given; every amplitude 0 (and `noise` false) means that effect is off.
    Ranges are what the validator accepts; docs/sim-rig.md says what a real camera shows and why each preset's
    value was chosen."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    preset: PresetName = "none"
    light_cone_deg: float = Field(0.0, ge=0, le=60, description="key light direction uniform within this half-angle "
                                  "cone about render.light_direction, deg")
    light_intensity: float = Field(0.0, ge=0, le=0.5, description="key light (diffuse coefficient) scaled by "
                                   "U(1 - x, 1 + x)")
    exposure_ev: float = Field(0.0, ge=0, le=2, description="exposure error U(-x, x) stops: every channel x 2**ev")
    white_balance_mired: float = Field(0.0, ge=0, le=100, description="white balance error along the colour "
                                       "temperature axis, U(-x, x) mired (1e6 / K); + is a warmer cast")
    tint: float = Field(0.0, ge=0, le=0.2, description="green gain U(1 - x, 1 + x): the green-magenta axis")
    noise: bool = Field(False, description="shot and read noise at a 12-bit ADC")
    full_scale_e: float = Field(4000.0, ge=100, le=100_000, description="photo-electrons at full scale (full well "
                                "over analogue gain); shot noise at full scale is sqrt(full_scale_e)")
    read_noise_e: float = Field(4.0, ge=0, le=200, description="read noise, electrons rms")
    response: Literal["srgb", "linear"] = Field("srgb", description="8-bit output of the linear signal: sRGB "
                                                "(UVC cameras) or linear (machine-vision cameras, gamma off)")
    dust_spots: int = Field(0, ge=0, le=50, description="soft dust shadows on the lens, fixed for the rig")
    dust_radius: float = Field(0.02, gt=0, le=0.2, description="a spot's radius, fraction of the image height "
                               "(each spot x U(0.5, 1.5))")
    dust_opacity: float = Field(0.06, ge=0, le=0.5, description="light a spot removes at its centre, at most "
                                "(each spot x U(0.5, 1))")
    pose_offset_mm: float = Field(0.0, ge=0, le=20, description="mounting error drawn once per rig, N(0, x) mm "
                                  "per camera axis")
    pose_offset_deg: float = Field(0.0, ge=0, le=5, description="mounting error drawn once per rig, N(0, x) deg "
                                   "per camera axis (rotation vector)")
    pose_jitter_mm: float = Field(0.0, ge=0, le=10, description="pose error per photograph, N(0, x) mm per axis")
    pose_jitter_deg: float = Field(0.0, ge=0, le=2, description="pose error per photograph, N(0, x) deg per axis")

    @model_validator(mode="before")
    @classmethod
    def _fill_from_preset(cls, data):
        """A known preset's values under the keys given (an unknown name is left to the `preset` field's error)."""
        if isinstance(data, dict) and isinstance(data.get("preset"), str) and data["preset"] in PRESETS:
            return {**PRESETS[data["preset"]], **data}
        return data

    @property
    def enabled(self) -> bool:
        """Any effect on: off, the camera returns exactly what the renderer drew."""
        dust = self.dust_spots > 0 and self.dust_opacity > 0
        return self.moves_view or self.noise or dust or any(
            v > 0 for v in (self.exposure_ev, self.white_balance_mired, self.tint, self.pose_offset_mm,
                            self.pose_offset_deg))

    @property
    def moves_view(self) -> bool:
        """The light or the pose changes from one photograph to the next: every photograph is a whole render
        (incremental rendering needs a view to repeat exactly)."""
        return any(v > 0 for v in (self.light_cone_deg, self.light_intensity, self.pose_jitter_mm,
                                   self.pose_jitter_deg))


@dataclass(frozen=True)
class Shot:
    """One photograph's draw: `jitter` (4 × 4, camera frame), the key light's `light_direction` and `diffuse`
    coefficient, the exposure `ev`, white balance `mired` and `tint`, the channel `gains` (R, G, B, linear) they
    give, and `rng`, the photograph's stream for its noise."""

    index: int
    jitter: np.ndarray
    light_direction: tuple[float, float, float]
    diffuse: float
    ev: float
    mired: float
    tint: float
    gains: tuple[float, float, float]
    rng: np.random.Generator


def _pose_delta(rng: np.random.Generator, sd_mm: float, sd_deg: float) -> np.ndarray:
    """A rigid transform with N(0, sd_mm) mm per axis and a rotation vector N(0, sd_deg) deg per axis; six normals
    drawn whatever the sizes."""
    t, r = rng.standard_normal(3), rng.standard_normal(3)
    out = np.eye(4)
    if sd_deg > 0:
        out[:3, :3] = Rotation.from_rotvec(r * math.radians(sd_deg)).as_matrix()
    if sd_mm > 0:
        out[:3, 3] = t * sd_mm * 1e-3
    return out


def white_balance_gains(mired: float, tint: float) -> np.ndarray:
    """Channel gains (R, G, B) of a white balance error: light `mired` warmer than the camera was balanced for,
    by Wien's law at the channels' effective wavelengths (gain_c ∝ exp(-c2 Δ(1/T) / λ_c), green kept at 1), and
    the green channel scaled by 1 + `tint`. +15 mired: R × 1.043, B × 0.934."""
    d_inv_t = mired * 1e-6
    k = np.array([_WIEN_C2_M_K / (nm * 1e-9) for nm in _CHANNEL_NM])
    g = np.exp(-(k - k[1]) * d_inv_t)
    g[1] = 1.0 + tint
    return g


def _responses(kind: str) -> tuple[np.ndarray, np.ndarray]:
    """(to_linear: 256 float64, the linear signal of each 8-bit level; from_adc: 4096 uint8, the 8-bit output of
    each ADC code). sRGB is IEC 61966-2-1's curve."""
    v = np.arange(256) / 255.0
    q = np.arange(_ADC_MAX + 1) / _ADC_MAX
    if kind == "linear":
        return v, np.round(q * 255).astype(np.uint8)
    lin = np.where(v <= 0.04045, v / 12.92, ((v + 0.055) / 1.055) ** 2.4)
    enc = np.where(q <= 0.0031308, 12.92 * q, 1.055 * q ** (1 / 2.4) - 0.055)
    return lin, np.round(enc * 255).astype(np.uint8)


def _noise_quantiles() -> np.ndarray:
    """256 equiprobable quantiles of N(0, 1) (midpoints), scaled to unit variance: a random byte per pixel picks
    one, which gives Gaussian noise truncated at ±2.9 sd at the cost of a byte."""
    z = ndtri((np.arange(256) + 0.5) / 256)
    return (z / z.std()).astype(np.float32)


_Z = _noise_quantiles()


def _random_bytes(rng: np.random.Generator, shape) -> np.ndarray:
    """Uniform random bytes in `shape`: the bit generator's raw 64-bit words, eight bytes each (a third of the
    cost of `integers(0, 256, dtype=uint8)`)."""
    n = int(np.prod(shape))
    return rng.bit_generator.random_raw(-(-n // 8)).view(np.uint8)[:n].reshape(shape)


class Look:
    """The variation of one camera (`name`) on a rig of `seed`: its mounting error and dust drawn now, each
    photograph's `shot(n)` drawn from n, `view()` the pose to render from and `develop()` the image it gives."""

    def __init__(self, config: LookConfig, seed: int, name: str) -> None:
        self.config = c = config
        self._key = zlib.crc32(name.encode())
        self._seed = seed
        run = np.random.default_rng([seed, 4, self._key])
        self.pose_offset = _pose_delta(run, c.pose_offset_mm, c.pose_offset_deg)
        self._spots = run.random((c.dust_spots, 4))     # centre x, y (fractions), size, opacity draws
        self._to_linear, self._from_adc = _responses(c.response)
        self._dust: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        self._scratch: dict[tuple[int, ...], np.ndarray] = {}

    def shot(self, n: int, light_direction, diffuse: float) -> Shot:
        """Photograph n's draw; `light_direction` and `diffuse` are the nominal key light (render config)."""
        c = self.config
        rng = np.random.default_rng([self._seed, 5, self._key, n])
        jitter = _pose_delta(rng, c.pose_jitter_mm, c.pose_jitter_deg)
        u = rng.random(6)
        light = tuple(float(x) for x in light_direction)
        if c.light_cone_deg > 0:
            light = _in_cone(np.asarray(light_direction, dtype=float), math.radians(c.light_cone_deg), u[0], u[1])
        scale = 1.0 + c.light_intensity * (2 * u[2] - 1)
        ev = c.exposure_ev * (2 * u[3] - 1)
        mired = c.white_balance_mired * (2 * u[4] - 1)
        tint = c.tint * (2 * u[5] - 1)
        gains = white_balance_gains(mired, tint) * 2.0 ** ev
        return Shot(n, jitter, light, float(diffuse) * scale, float(ev), float(mired), float(tint),
                    tuple(float(g) for g in gains), rng)

    def view(self, commanded_pose: np.ndarray, shot: Shot) -> np.ndarray:
        """The pose the image is rendered from: the commanded one moved by the mounting error, then the jitter."""
        return np.asarray(commanded_pose, dtype=float) @ self.pose_offset @ shot.jitter

    def develop(self, rgb: np.ndarray, shot: Shot) -> np.ndarray:
        """The photograph a camera takes of the rendered `rgb` (h, w, 3 uint8): dust, channel gains, noise,
        clipping at full scale and the 8-bit response; a new array."""
        c = self.config
        if c.dust_spots and c.dust_opacity > 0:
            rgb = self._add_dust(rgb)
        lin = self._to_linear[None, :] * np.asarray(shot.gains)[:, None]             # (3, 256), 1 = full scale
        if c.noise:
            # Signal in electrons s = lin · full_scale_e; shot noise var s (Poisson), read noise var r²; in ADC
            # codes x = (s + sqrt(s + r²) z) / full_scale_e · 4095, clipped to the ADC's range, then the response:
            # one table per channel of (rendered level, noise quantile) → output level, indexed by level · 256 + a
            # random byte.
            e = c.full_scale_e
            mean = (lin * _ADC_MAX).astype(np.float32)
            sd = (np.sqrt(lin * e + c.read_noise_e ** 2) * (_ADC_MAX / e)).astype(np.float32)
            x = sd[:, :, None] * _Z
            x += mean[:, :, None] + np.float32(0.5)
            np.clip(x, 0, _ADC_MAX, out=x)
            table = self._from_adc.take(x.astype(np.uint16)).reshape(3, 1 << 16)
            idx = self._scratch.get(rgb.shape)
            if idx is None:     # kept: a fresh 2 MB array a photograph costs page faults worth half the work
                idx = self._scratch[rgb.shape] = np.empty(rgb.shape, dtype=np.uint16)
            np.multiply(rgb, 256, out=idx, dtype=np.uint16)
            idx |= _random_bytes(shot.rng, rgb.shape)
        else:
            table = self._from_adc.take(np.clip(np.rint(lin * _ADC_MAX), 0, _ADC_MAX).astype(np.intp))
            idx = rgb
        out = np.empty(rgb.shape, dtype=np.uint8)
        for ch in range(3):          # per channel: a contiguous table each, uint16 indices (no channel offset)
            out[..., ch] = table[ch].take(idx[..., ch])
        return out

    def _add_dust(self, rgb: np.ndarray) -> np.ndarray:
        """Dust attenuates the light before it reaches the sensor: each spot a soft disc (Gaussian, sd = radius /
        2, cut at the radius) removing up to its opacity; applied, in linear light, to the pixels it covers."""
        h, w = rgb.shape[:2]
        if (h, w) not in self._dust:
            c = self.config
            t = np.ones((h, w), dtype=np.float64)
            for fx, fy, fs, fo in self._spots:
                r = c.dust_radius * h * (0.5 + fs)
                cx, cy = fx * w, fy * h
                x0, x1 = max(0, int(cx - r)), min(w, int(cx + r) + 1)
                y0, y1 = max(0, int(cy - r)), min(h, int(cy + r) + 1)
                yy, xx = np.mgrid[y0:y1, x0:x1]
                d2 = (xx - cx) ** 2 + (yy - cy) ** 2
                a = c.dust_opacity * (0.5 + 0.5 * fo) * np.exp(-d2 / (2 * (r / 2) ** 2)) * (d2 <= r * r)
                t[y0:y1, x0:x1] *= 1 - a
            where = np.flatnonzero(t < 1 - 1e-4)
            self._dust[(h, w)] = (where, t.ravel()[where][:, None])
        where, trans = self._dust[(h, w)]
        out = rgb.reshape(-1, 3).copy()
        q = np.rint(self._to_linear[out[where]] * trans * _ADC_MAX).astype(np.intp)
        out[where] = self._from_adc[q]
        return out.reshape(rgb.shape)

    def describe(self) -> dict:
        """For the camera's identity (the manifest's `devices`): the configuration with its preset, and what was
        drawn once for this rig (the mounting error)."""
        r = Rotation.from_matrix(self.pose_offset[:3, :3]).as_rotvec(degrees=True)
        return {**self.config.model_dump(mode="json"), "enabled": self.config.enabled,
                "pose_offset_drawn": {"position_mm": [round(float(v) * 1e3, 4) for v in self.pose_offset[:3, 3]],
                                      "rotation_vector_deg": [round(float(v), 4) for v in r]}}


def _in_cone(axis: np.ndarray, half_angle: float, u0: float, u1: float) -> tuple[float, float, float]:
    """A direction uniform (by solid angle) within `half_angle` of `axis`, as long as `axis`."""
    norm = float(np.linalg.norm(axis))
    n = axis / norm
    e1 = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(n, e1)
    cos_a = 1.0 - u0 * (1.0 - math.cos(half_angle))
    sin_a = math.sqrt(max(0.0, 1.0 - cos_a * cos_a))
    phi = 2 * math.pi * u1
    d = (sin_a * math.cos(phi) * e1 + sin_a * math.sin(phi) * e2 + cos_a * n) * norm
    return float(d[0]), float(d[1]), float(d[2])


__all__ = ["LookConfig", "Look", "PRESETS", "Shot", "white_balance_gains"]
