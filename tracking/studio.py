"""What a real studio adds to a simulated sequence (``statbody synth sequence --studio``).

- **A placed light and the body's cast shadow on the floor**: an area light (a disc of ``light_radius``
  facing down, ``light_samples`` points on it) at ``light`` (or a random place 2.4-3.2 m up, 1.2-2.5 m
  to the side). For every camera pixel that sees the floor (Z = 0), rays from its floor point to the
  light samples are tested against the posed body (open3d RaycastingScene, embree); the fraction that
  is blocked darkens the floor by up to a darkness drawn per sequence in [0.5, 1] x ``shadow_darkness``
  (soft edges from the area light). Only the
  floor pixels inside the shadow's footprint (the body projected from the light onto the floor) are cast.
  The body is shaded by the same light.
- **Exposure and white-balance drift per camera and frame**: a smooth random exposure curve (log gain,
  sum of slow sines, amplitude ``exposure_drift``), per-channel colour drift (``colour_drift``) and
  frame-to-frame flicker (``flicker``), applied to the whole image.
- **A background plate at another exposure**: the empty-scene image is written with its own gain
  (log gain ``plate_exposure`` to 1.5 x that, either sign, plus colour) and its own noise.
- **Stronger sensor noise**: ``noise`` (0-255 standard deviation) replaces the plain simulator's.

Every effect is recorded in ``gt.npz`` (``light_position``, ``shadow_darkness``, ``exposure_gain`` (F, C, 3)
B, G, R per frame and camera, ``plate_gain`` (C, 3)) and the shadow itself in ``shadows/<cam>/NNNNNN.png`` (255 where the
floor is darkened by more than 5 % of full shadow), for evaluation only.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .cameras import Camera


@dataclass(frozen=True)
class StudioConfig:
    """Studio nuisances of a simulated sequence (module doc).

    light: (3,) light centre in the world (metres), None = random per seed; light_radius (m) and
    light_samples: the area light; shadow_darkness: the largest fraction of the floor's light removed in
    full shadow (each sequence draws its own in [0.5, 1] x this); exposure_drift, colour_drift, flicker: log-gain amplitudes; plate_exposure: smallest log
    gain between the plate and the sequence's mean exposure; noise: sensor noise sd (0-255).
    """

    light: tuple[float, float, float] | None = None
    light_radius: float = 0.25
    light_samples: int = 8
    shadow_darkness: float = 0.6
    exposure_drift: float = 0.12
    colour_drift: float = 0.03
    flicker: float = 0.01
    plate_exposure: float = 0.1
    noise: float = 4.5

    def __post_init__(self):
        if self.light is not None and (len(self.light) != 3 or self.light[2] <= 0.5):
            raise ValueError(f"light must be (x, y, z) metres with z > 0.5 (above the body's feet), not {self.light}")
        if not 0.0 <= self.shadow_darkness <= 1.0:
            raise ValueError(f"shadow_darkness must be within [0, 1], not {self.shadow_darkness}")
        if self.light_samples < 1:
            raise ValueError(f"light_samples must be >= 1, not {self.light_samples}")


def place_light(config: StudioConfig, centre: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(3,) light position: ``config.light`` or a random one above and to the side of ``centre`` (2,)."""
    if config.light is not None:
        return np.asarray(config.light, dtype=np.float64)
    az = rng.uniform(0, 2 * np.pi)
    r = rng.uniform(1.2, 2.5)
    return np.array([centre[0] + r * np.cos(az), centre[1] + r * np.sin(az), rng.uniform(2.4, 3.2)])


def light_samples(light: np.ndarray, radius: float, n: int) -> np.ndarray:
    """(n, 3) points on a horizontal disc of ``radius`` about ``light`` (a sunflower spiral: even, fixed)."""
    if n == 1 or radius <= 0:
        return np.asarray(light, dtype=np.float64)[None].repeat(n, axis=0)
    k = np.arange(n) + 0.5
    r = radius * np.sqrt(k / n)
    a = k * np.pi * (3.0 - np.sqrt(5.0))
    return np.asarray(light, dtype=np.float64) + np.stack([r * np.cos(a), r * np.sin(a), np.zeros(n)], axis=1)


class FloorShadows:
    """Cast shadows of a posed body on the floor (Z = 0), per camera pixel (see the module doc).

    The shadow is cast on a grid of every second pixel (at the centres of 2x2 pixel blocks) and
    interpolated bilinearly to full resolution: the area light's shadow is soft, and a quarter of the rays
    keep the simulator fast.
    """

    def __init__(self, cameras: list[Camera], light: np.ndarray, darkness: float, config: StudioConfig):
        """``darkness``: fraction of the floor's light removed in full shadow."""
        self.light = np.asarray(light, dtype=np.float64)
        self.samples = light_samples(self.light, config.light_radius, config.light_samples).astype(np.float32)
        self.darkness = float(darkness)
        self.grids = []  # per camera: (grid (h, w), flat grid indices (n,), floor points (n, 3)) of grid pixels that see the floor
        for c in cameras:
            gw, gh = (c.width + 1) // 2, (c.height + 1) // 2
            uu, vv = np.meshgrid(2.0 * np.arange(gw) + 0.5, 2.0 * np.arange(gh) + 0.5)
            d = c.pixel_rays(np.stack([uu.ravel(), vv.ravel()], axis=1))
            o = c.centre
            with np.errstate(divide="ignore", invalid="ignore"):
                t = -o[2] / d[:, 2]
            idx = np.flatnonzero((d[:, 2] < -1e-6) & (t > 0) & (t < 30.0))
            self.grids.append(((gh, gw), idx, (o + t[idx, None] * d[idx]).astype(np.float32)))

    def footprint(self, vertices: np.ndarray, margin: float) -> tuple[float, float, float, float]:
        """(x0, y0, x1, y1) floor box of the body ``vertices`` (n, 3) projected from the light, grown by ``margin`` (m)."""
        L = self.light
        v = vertices[vertices[:, 2] < L[2] - 0.05]
        s = L[2] / (L[2] - v[:, 2])
        p = L[:2] + s[:, None] * (v[:, :2] - L[:2])
        lo, hi = p.min(axis=0) - margin, p.max(axis=0) + margin
        return float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1])

    def factors(self, scene, vertices: np.ndarray, cameras: list[Camera]) -> list[np.ndarray]:
        """Per camera the (H, W) float32 floor brightness factor (1 = lit, ``1 - darkness`` = full shadow)
        for the body (``vertices`` (n, 3)) in the open3d ``scene``."""
        import open3d as o3d

        spread = float(np.ptp(self.samples[:, :2], axis=0).max()) if len(self.samples) > 1 else 0.0
        x0, y0, x1, y1 = self.footprint(vertices, 0.1 + spread)
        n = self.samples.shape[0]
        out = []
        for ((gh, gw), idx, pts), cam in zip(self.grids, cameras):
            f = np.ones(gh * gw, np.float32)
            sel = np.flatnonzero((pts[:, 0] >= x0) & (pts[:, 0] <= x1) & (pts[:, 1] >= y0) & (pts[:, 1] <= y1))
            if sel.size:
                p = pts[sel]
                rays = np.empty((sel.size, n, 6), np.float32)
                rays[..., :3] = p[:, None]
                rays[..., 2] += 1e-3
                rays[..., 3:] = self.samples[None] - p[:, None]  # t in [0, 1] reaches the light
                hit = scene.test_occlusions(o3d.core.Tensor(rays.reshape(-1, 6)), tnear=0.0, tfar=1.0).numpy()
                f[idx[sel]] = 1.0 - self.darkness * hit.reshape(-1, n).mean(axis=1, dtype=np.float32)
            full = cv2.resize(f.reshape(gh, gw), (2 * gw, 2 * gh), interpolation=cv2.INTER_LINEAR)
            out.append(full[: cam.height, : cam.width])
        return out


def exposure_curves(n_frames: int, n_cams: int, config: StudioConfig, rng: np.random.Generator) -> np.ndarray:
    """(F, C, 3) B, G, R gains per frame and camera: a smooth exposure curve per camera (two slow sines of
    random period 1.5-6 s at 30 fps and phase, amplitude ``exposure_drift`` in log gain), colour drift per
    channel (``colour_drift``) and flicker (``flicker``, per frame)."""
    t = np.arange(n_frames)[:, None] / 30.0
    gains = np.empty((n_frames, n_cams, 3))
    for c in range(n_cams):
        expo = np.zeros((n_frames, 1))
        for _ in range(2):
            expo += 0.5 * config.exposure_drift * np.sin(2 * np.pi * t / rng.uniform(1.5, 6.0) + rng.uniform(0, 2 * np.pi))
        colour = np.zeros((n_frames, 3))
        for k in range(3):
            colour[:, k] = config.colour_drift * np.sin(2 * np.pi * t[:, 0] / rng.uniform(2.0, 8.0) + rng.uniform(0, 2 * np.pi))
        colour -= colour.mean(axis=1, keepdims=True)  # white balance: the channels drift against each other
        flick = config.flicker * rng.standard_normal((n_frames, 1))
        gains[:, c] = np.exp(expo + colour + flick)
    return gains


def plate_gains(n_cams: int, config: StudioConfig, rng: np.random.Generator) -> np.ndarray:
    """(C, 3) gains of the background plates: log exposure +-[plate_exposure, 1.5 plate_exposure] and a
    colour cast of up to ``colour_drift``."""
    expo = rng.choice([-1.0, 1.0], n_cams) * rng.uniform(config.plate_exposure, 1.5 * config.plate_exposure, n_cams)
    colour = rng.uniform(-config.colour_drift, config.colour_drift, (n_cams, 3))
    return np.exp(expo[:, None] + colour - colour.mean(axis=1, keepdims=True))
