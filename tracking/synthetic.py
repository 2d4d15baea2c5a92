"""Synthetic calibrated multi-camera sequences of a statbody body with known parameters.

``synth_sequence`` poses an asset with a motion (``tracking.motions``: walk, wave, squat, turn, circle,
hop, kick, cross; or a BVH file retargeted onto the asset's skeleton), optionally turned to face a given
heading or with its back to the cameras, places 2+ cameras around it with realistic intrinsics and lens
distortion (pushed back until the whole motion stays in view), ray-casts the body (open3d / embree,
distortion exact per pixel) over a cluttered background with sensor noise, and writes the layout of
``../shared/sequences/dev-*``: ``images/<cam>/NNNNNN.jpg``, ``background/<cam>.jpg`` (empty scene, own
noise), ``masks/<cam>/NNNNNN.png`` (true silhouettes), ``intri.yml`` / ``extri.yml`` (EasyMocap),
``gt.npz`` (vertices, joints, pose, translation, shape, stature) and ``meta.json``. With a
``StudioConfig`` (``--studio``, ``tracking.studio``) a placed light casts the body's soft shadow on the
floor, exposure and colour drift per camera and frame, the plate is shot at another exposure and the
noise is stronger (``shadows/<cam>/*.png`` and the gains in ``gt.npz`` record it). World frame = asset
frame: metres, +Z up, floor at Z = 0. Deterministic for a seed; the studio's own draws come from a
second stream, so a studio sequence is its plain twin (same body, motion, cameras, room) plus the studio.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from formats import BodyAsset
from formats.atomic import OutputError, atomic_path, write_bytes, write_json

from .body import BodyModel, skeleton_roles, stature
from .cameras import Camera, look_at, write_easymocap
from .motions import face, procedural_motion
from .studio import FloorShadows, StudioConfig, exposure_curves, place_light, plate_gains



HEADINGS = ("away", "towards")


@dataclass(frozen=True)
class SynthConfig:
    """Settings of a synthetic sequence.

    cams / frames / res (width, height) / fps; motion: one of ``tracking.motions.MOTIONS`` or a path to a
    .bvh file; seed: random seed (shape, cameras, background, noise); shape_sigma: spread of the sampled
    shape (b ~ N(0, shape_sigma^2), clipped to +-2.5); distortion: realistic lens distortion (else none);
    noise: sensor noise standard deviation (0-255; the studio's replaces it); jpeg_quality: image
    compression; heading: where the first frame faces: degrees about +Z (0 = -Y), ``away`` (the back
    to the cameras: away from their mean direction, or from cam0 when they surround the subject),
    ``towards``, or None (the motion's own, random for the procedural ones); studio: the studio's light,
    shadow, drift and noise (``tracking.studio.StudioConfig``), None = plain.
    """

    cams: int = 2
    frames: int = 60
    res: tuple[int, int] = (640, 480)
    fps: float = 30.0
    motion: str = "walk"
    seed: int = 0
    shape_sigma: float = 1.0
    distortion: bool = True
    noise: float = 2.0
    jpeg_quality: int = 92
    heading: float | str | None = None
    studio: StudioConfig | None = None

    def __post_init__(self):
        if isinstance(self.heading, str) and self.heading not in HEADINGS:
            raise ValueError(f"heading must be degrees, {' or '.join(HEADINGS)}, not {self.heading!r}")


# ------------------------------------------------------------------ cameras and scene
def make_rig(n: int, res: tuple[int, int], rng: np.random.Generator, distortion: bool = True,
             target: np.ndarray = np.array([0.0, 0.0, 0.95])) -> list[Camera]:
    """``n`` cameras on a ring around ``target`` (radius 3.6-4.4 m, height 1.1-2.0 m), realistic intrinsics."""
    w, h = res
    span = np.pi / 2 if n == 2 else 2 * np.pi
    az0 = rng.uniform(0, 2 * np.pi)
    cams = []
    for i in range(n):
        az = az0 + (span * i / (n - 1) if n == 2 else span * i / n) + rng.uniform(-0.15, 0.15)
        radius = rng.uniform(3.6, 4.4)
        centre = np.array([radius * np.cos(az), radius * np.sin(az), rng.uniform(1.1, 2.0)])
        look = target + rng.uniform(-0.1, 0.1, 3) * [1, 1, 0.5]
        R, T = look_at(centre, look)
        f = w * rng.uniform(0.95, 1.2)
        K = np.array([[f, 0.0, w / 2 + rng.uniform(-8, 8)], [0.0, f * rng.uniform(0.998, 1.002), h / 2 + rng.uniform(-8, 8)], [0, 0, 1]])
        dist = np.array([rng.uniform(-0.2, -0.05), rng.uniform(0.0, 0.08), rng.uniform(-1e-3, 1e-3), rng.uniform(-1e-3, 1e-3), 0.0]) if distortion else np.zeros(5)
        cams.append(Camera(f"cam{i}", K, dist, R, T, w, h))
    return cams


def keep_in_view(cams: list[Camera], points: np.ndarray, margin: float = 0.01, step: float = 0.08) -> list[Camera]:
    """The cameras, each moved back along its optical axis (in steps of ``step`` x its distance to the
    points' centre, at most 20) until every point (N, 3) is in front of it and projects at least
    ``margin`` x the image size inside its borders (a walk through the area stays in view)."""
    out = []
    centre = points.mean(axis=0)
    for c in cams:
        for _ in range(20):
            uv, front = c.project(points)
            mx, my = margin * c.width, margin * c.height
            if front.all() and (uv[:, 0] >= mx).all() and (uv[:, 0] <= c.width - 1 - mx).all() and \
                    (uv[:, 1] >= my).all() and (uv[:, 1] <= c.height - 1 - my).all():
                break
            pos = c.centre - step * np.linalg.norm(c.centre - centre) * c.R[2]
            c = Camera(c.name, c.K, c.dist, c.R, -c.R @ pos, c.width, c.height)
        out.append(c)
    return out


def cluttered_background(res: tuple[int, int], rng: np.random.Generator) -> np.ndarray:
    """(H, W, 3) uint8 room-like background: wall and floor, coloured boxes, shelves, texture."""
    w, h = res
    wall = rng.uniform(110, 170, 3)
    img = np.empty((h, w, 3), np.float32)
    img[:] = wall
    horizon = int(h * rng.uniform(0.55, 0.75))
    img[horizon:] = rng.uniform(80, 140, 3)
    yy = np.linspace(0, 1, h, dtype=np.float32)[:, None, None]
    img *= 0.85 + 0.3 * yy[::-1]
    for _ in range(rng.integers(12, 22)):
        x0, y0 = rng.integers(0, w), rng.integers(0, h)
        bw, bh = rng.integers(15, w // 4), rng.integers(10, h // 4)
        colour = rng.uniform(30, 230, 3)
        if rng.random() < 0.7:
            cv2.rectangle(img, (int(x0), int(y0)), (int(x0 + bw), int(y0 + bh)), colour.tolist(), -1)
        else:
            cv2.ellipse(img, (int(x0), int(y0)), (int(bw // 2), int(bh // 2)), float(rng.uniform(0, 180)), 0, 360, colour.tolist(), -1)
    for _ in range(rng.integers(3, 7)):
        y = int(rng.integers(0, horizon))
        cv2.line(img, (0, y), (w, y + int(rng.integers(-20, 20))), rng.uniform(40, 200, 3).tolist(), int(rng.integers(1, 4)))
    tex = cv2.GaussianBlur(rng.normal(0, 6, (h, w)).astype(np.float32), (0, 0), 1.5)
    img += tex[..., None]
    return np.clip(img, 0, 255).astype(np.uint8)


def part_colours(asset: BodyAsset, rng: np.random.Generator) -> np.ndarray:
    """(k, 3) float32 BGR albedo per vertex: skin, shirt, trousers, shoes by body part."""
    roles = skeleton_roles(asset)
    skin = rng.uniform([90, 120, 170], [150, 170, 225])
    shirt = rng.uniform(30, 220, 3)
    trousers = rng.uniform(20, 150, 3)
    shoes = rng.uniform(10, 60, 3)
    J = asset.n_joints
    colour_of_joint = np.tile(shirt, (J, 1))
    for chain in roles.legs:
        colour_of_joint[list(chain)] = trousers
        if len(chain) > 2:
            colour_of_joint[list(chain[2:])] = shoes
    for chain in roles.arms:
        if len(chain) > 1:
            colour_of_joint[list(chain[1:])] = skin if rng.random() < 0.5 else shirt
        if len(chain) > 2:
            colour_of_joint[list(chain[2:])] = skin
    colour_of_joint[list(roles.spine[-2:])] = skin
    colour_of_joint[roles.spine[0]] = trousers
    w = asset.skin_weight_matrix
    return (w @ colour_of_joint).astype(np.float32)


class Renderer:
    """Ray-casts a posed mesh into cameras with exact lens distortion (open3d RaycastingScene)."""

    def __init__(self, cameras: list[Camera], faces: np.ndarray):
        import open3d as o3d

        self.o3d = o3d
        self.cameras = cameras
        self.faces = np.ascontiguousarray(faces, dtype=np.uint32)
        self.rays = []
        for c in cameras:
            uu, vv = np.meshgrid(np.arange(c.width, dtype=np.float64), np.arange(c.height, dtype=np.float64))
            d = c.pixel_rays(np.stack([uu.ravel(), vv.ravel()], axis=1)).astype(np.float32)
            self.rays.append(d.reshape(c.height, c.width, 3))

    def scene(self, vertices: np.ndarray):
        """The open3d ray-casting scene of the body posed as ``vertices`` (k, 3)."""
        o3d = self.o3d
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(self.faces))
        return scene

    def render(self, scene, vertices: np.ndarray, colours: np.ndarray, light: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, tuple]]:
        """Per camera: (shaded BGR float32 patch, bool mask patch, (x0, y0, x1, y1) box) of the body posed
        as ``vertices`` (k, 3) in ``scene`` (``Renderer.scene``), lit from the unit direction ``light`` (3,)."""
        o3d = self.o3d
        out = []
        for c, rays in zip(self.cameras, self.rays):
            uv, front = c.project(vertices)
            x0, y0 = np.floor(uv[front].min(axis=0)).astype(int) - 3
            x1, y1 = np.ceil(uv[front].max(axis=0)).astype(int) + 4
            x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, c.width), min(y1, c.height)
            if x1 <= x0 or y1 <= y0:
                out.append((np.zeros((0, 0, 3), np.float32), np.zeros((0, 0), bool), (0, 0, 0, 0)))
                continue
            d = rays[y0:y1, x0:x1].reshape(-1, 3)
            o = np.broadcast_to(c.centre.astype(np.float32), d.shape)
            ans = scene.cast_rays(o3d.core.Tensor(np.ascontiguousarray(np.concatenate([o, d], axis=1))))
            tid = ans["primitive_ids"].numpy().astype(np.int64)
            hit = np.isfinite(ans["t_hit"].numpy())
            uvb = ans["primitive_uvs"].numpy()
            n = ans["primitive_normals"].numpy()
            shade = np.zeros((d.shape[0], 3), np.float32)
            if hit.any():
                f = self.faces[tid[hit]].astype(np.int64)
                b1, b2 = uvb[hit, 0:1], uvb[hit, 1:2]
                col = colours[f[:, 0]] * (1 - b1 - b2) + colours[f[:, 1]] * b1 + colours[f[:, 2]] * b2
                nn = n[hit]
                lam = np.clip(nn @ light, 0, None)[:, None]
                rim = np.abs(np.einsum("ij,ij->i", nn, d[hit]))[:, None]  # darker at grazing angles
                shade[hit] = col * (0.35 + 0.65 * lam) * (0.75 + 0.25 * rim)
            out.append((shade.reshape(y1 - y0, x1 - x0, 3), hit.reshape(y1 - y0, x1 - x0), (x0, y0, x1, y1)))
        return out


def sample_shape(asset: BodyAsset, rng: np.random.Generator, sigma: float = 1.0) -> np.ndarray:
    """(t,) shape parameters b ~ N(0, sigma^2) clipped to +-2.5 sigma."""
    return np.clip(rng.normal(0.0, sigma, asset.n_components), -2.5, 2.5)


# ------------------------------------------------------------------ the sequence
def synth_motion(asset: BodyAsset, config: SynthConfig, shape: np.ndarray, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray]:
    """Poses (F, J, 3) and translations (F, 3) of ``config.motion`` (procedural or a BVH file)."""
    if str(config.motion).lower().endswith(".bvh"):
        from .retarget import retarget_bvh

        return retarget_bvh(asset, config.motion, config.frames, config.fps, shape)
    return procedural_motion(asset, config.motion, config.frames, config.fps, shape, rng)


def heading_towards_cameras(cams: list[Camera], position: np.ndarray) -> float:
    """Heading (rad, 0 = -Y) that faces the cameras from floor ``position`` (2,): their mean direction,
    or cam0's when they surround the position (the mean direction is short)."""
    d = np.array([c.centre[:2] - position for c in cams])
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    m = d.mean(axis=0)
    if np.linalg.norm(m) < 0.3:
        m = d[0]
    return float(np.arctan2(m[0], -m[1]))  # forward (sin h, -cos h) = m


def synth_sequence(asset: BodyAsset, out_dir: str | Path, config: SynthConfig = SynthConfig(), shape: np.ndarray | None = None,
                   overwrite: bool = False, progress: bool = False) -> Path:
    """Render a synthetic sequence into ``out_dir`` (created; must be empty unless ``overwrite``)."""
    out = Path(out_dir)
    if config.cams < 1 or config.frames < 1:
        raise ValueError(f"need at least one camera and one frame (got cams={config.cams}, frames={config.frames})")
    w, h = config.res
    if w < 32 or h < 32:
        raise ValueError(f"resolution {w}x{h} is too small")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise OutputError(f"{out} exists and is not empty; refusing to overwrite it (pass overwrite / --overwrite)")
    rng = np.random.default_rng(config.seed)
    b = sample_shape(asset, rng, config.shape_sigma) if shape is None else np.asarray(shape, dtype=np.float64)
    poses, trans = synth_motion(asset, config, b, rng)
    frames = poses.shape[0]
    cams = make_rig(config.cams, config.res, rng, config.distortion, target=np.array([*trans[:, :2].mean(axis=0), 0.95]))
    if config.heading is not None:
        if isinstance(config.heading, str):
            toward = heading_towards_cameras(cams, trans[0, :2] + asset.joints_of(asset.shaped_vertices(b))[0, :2])
            target = toward + (np.pi if config.heading == "away" else 0.0)
        else:
            target = np.radians(float(config.heading))
        poses, trans = face(asset, poses, trans, b, target)
    colours = part_colours(asset, rng)
    light = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.6, -0.2), 1.0])
    light /= np.linalg.norm(light)
    backgrounds = [cluttered_background(config.res, rng) for _ in cams]
    verts, joints = asset.evaluate(np.broadcast_to(b, (frames, b.size)), poses, trans)
    cams = keep_in_view(cams, verts[::2, ::20].reshape(-1, 3))
    renderer = Renderer(cams, asset.faces)
    studio = config.studio
    noise = config.noise
    if studio is not None:
        srng = np.random.default_rng([config.seed, 1])  # the plain twin's draws stay as they are
        light_pos = place_light(studio, trans[:, :2].mean(axis=0), srng)
        darkness = srng.uniform(0.5, 1.0) * studio.shadow_darkness
        shadows = FloorShadows(cams, light_pos, darkness, studio)
        gains = exposure_curves(frames, len(cams), studio, srng)
        plates = plate_gains(len(cams), studio, srng)
        noise = studio.noise
        rng = srng

    out.mkdir(parents=True, exist_ok=True)
    for sub in ("images", "masks") + (("shadows",) if studio is not None else ()):
        for c in cams:
            (out / sub / c.name).mkdir(parents=True, exist_ok=True)
    (out / "background").mkdir(exist_ok=True)
    enc = [int(cv2.IMWRITE_JPEG_QUALITY), int(config.jpeg_quality)]
    for k, (c, bg) in enumerate(zip(cams, backgrounds)):
        plate = bg.astype(np.float32) * (plates[k].astype(np.float32) if studio is not None else 1.0)
        noisy = np.clip(plate + rng.normal(0, noise, bg.shape), 0, 255).astype(np.uint8)
        write_bytes(out / "background" / f"{c.name}.jpg", cv2.imencode(".jpg", noisy, enc)[1].tobytes(), overwrite)
    iterator = range(frames)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc="render", unit="frame")
    for i in iterator:
        scene = renderer.scene(verts[i])
        if studio is not None:
            d = light_pos - verts[i].mean(axis=0)
            light = d / np.linalg.norm(d)
            floor = shadows.factors(scene, verts[i], cams)
        for k, (c, bg, (shade, hit, box)) in enumerate(zip(cams, backgrounds, renderer.render(scene, verts[i], colours, light))):
            img = bg.astype(np.float32)
            if studio is not None:
                img *= floor[k][..., None]
            mask = np.zeros((h, w), np.uint8)
            x0, y0, x1, y1 = box
            if hit.size:
                patch = img[y0:y1, x0:x1]
                patch[hit] = shade[hit]
                mask[y0:y1, x0:x1][hit] = 255
            # slight optical blur, the studio's exposure, sensor noise, then JPEG
            img = cv2.GaussianBlur(img, (0, 0), 0.6)
            if studio is not None:
                img *= gains[i, k].astype(np.float32)
                dark = (floor[k] < 1.0 - 0.05 * darkness) & (mask == 0)
                write_bytes(out / "shadows" / c.name / f"{i:06d}.png", cv2.imencode(".png", dark.astype(np.uint8) * 255)[1].tobytes(), overwrite)
            img = np.clip(img + rng.normal(0, noise, img.shape), 0, 255).astype(np.uint8)
            write_bytes(out / "images" / c.name / f"{i:06d}.jpg", cv2.imencode(".jpg", img, enc)[1].tobytes(), overwrite)
            write_bytes(out / "masks" / c.name / f"{i:06d}.png", cv2.imencode(".png", mask)[1].tobytes(), overwrite)
    write_easymocap(cams, out, overwrite)
    extra = {}
    if studio is not None:
        extra = {"light_position": light_pos, "shadow_darkness": np.float64(darkness), "exposure_gain": gains, "plate_gain": plates}
    with atomic_path(out / "gt.npz", overwrite) as tmp:
        np.savez_compressed(
            tmp, vertices=verts.astype(np.float32), faces=asset.faces.astype(np.int32), joints=joints.astype(np.float32),
            joint_names=np.asarray(asset.joint_names, dtype=str), poses=poses, translations=trans, shape=b,
            stature_m=np.float64(stature(asset, b)), **extra,
        )
    meta = {"cams": [c.name for c in cams], "frames": int(frames), "fps": float(config.fps), "res": [w, h],
            "motion": str(config.motion), "seed": int(config.seed), "stature_m": stature(asset, b), "studio": studio is not None,
            "asset": {"name": asset.metadata.get("name"), "checksum": asset.metadata.get("checksum")},
            "config": asdict(config)}
    write_json(out / "meta.json", json.loads(json.dumps(meta)), overwrite)
    return out


# ------------------------------------------------------------------ evaluation against the simulation
def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Angles (deg) between the vectors of a and b (..., 3)."""
    c = (a * b).sum(-1) / np.linalg.norm(a, axis=-1) / np.linalg.norm(b, axis=-1)
    return np.degrees(np.arccos(np.clip(c, -1.0, 1.0)))


def recovery_errors(asset: BodyAsset, seq: Path, tr) -> tuple[dict, dict, dict, np.ndarray, float, float]:
    """How well a track ``tr`` (the arrays of its ``track.npz``) recovers the simulated sequence ``seq``
    (its ``gt.npz``), over the second half of the sequence: per limb bone the direction (deg, world), per elbow
    and knee the flexion (deg, the angle between its two bones), the hip and knee DOFs (deg), the shape
    (sigma per component), posed vertices (mm) and stature (mm).

    Bone directions and flexion are compared rather than raw axis-angle values of the shoulders: the
    rest direction of a bone moves with the shape, so the same arm direction has different shoulder
    angles for a slightly different shape.
    """
    gt = np.load(seq / "gt.npz", allow_pickle=False)
    roles = skeleton_roles(asset)
    F = gt["joints"].shape[0]
    half = slice(F // 2, F)
    J, Jt = tr["joints"][half], gt["joints"][half]
    bones, flex = {}, {}
    for chain in roles.arms + roles.legs:
        for a, b in zip(chain[:2], chain[1:3]):
            bones[str(asset.joint_names[a])] = angle_deg(J[:, b] - J[:, a], Jt[:, b] - Jt[:, a]).mean()
        a, b, c = chain[:3]
        flex[str(asset.joint_names[b])] = np.abs(angle_deg(J[:, a] - J[:, b], J[:, c] - J[:, b])
                                                 - angle_deg(Jt[:, a] - Jt[:, b], Jt[:, c] - Jt[:, b])).mean()
    m = BodyModel(asset, "paper")
    true = np.stack([m.params_from_pose(t, p, gt["shape"]) for t, p in zip(gt["translations"], gt["poses"])])
    err = np.degrees(np.abs(tr["joint_angles"] - true[:, m.layout.angles]))[half].mean(axis=0)
    dof_err = dict(zip([str(n) for n in tr["dof_names"]], err))
    b_err = np.abs(tr["shape"][-1] - gt["shape"])
    v_err = np.linalg.norm(tr["vertices"] - gt["vertices"], axis=2)[half].mean() * 1000.0
    stature_err = abs(stature(asset, tr["shape"][-1]) - float(gt["stature_m"])) * 1000.0
    return bones, flex, dof_err, b_err, v_err, stature_err
