"""Synthetic calibrated multi-camera sequences of a statbody body with known parameters.

``synth_sequence`` poses an asset with a motion (procedural ``walk``, ``wave``, ``squat`` or a BVH file
retargeted onto the asset's skeleton), places 2+ cameras around it with realistic intrinsics and lens
distortion, ray-casts the body (open3d / embree, distortion exact per pixel) over a cluttered
background with sensor noise, and writes the layout of ``../shared/sequences/dev-*``:
``images/<cam>/NNNNNN.jpg``, ``background/<cam>.jpg`` (empty scene, own noise), ``masks/<cam>/NNNNNN.png``
(true silhouettes), ``intri.yml`` / ``extri.yml`` (EasyMocap), ``gt.npz`` (vertices, joints, pose,
translation, shape, stature) and ``meta.json``. World frame = asset frame: metres, +Z up, floor at Z = 0.
Deterministic for a seed.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np

from formats import BodyAsset, rodrigues
from formats.atomic import OutputError, atomic_path, make_dir, write_bytes, write_json

from .body import BodyModel, skeleton_roles, stature
from .cameras import Camera, look_at, write_easymocap

MOTIONS = ("walk", "wave", "squat")


@dataclass(frozen=True)
class SynthConfig:
    """Settings of a synthetic sequence.

    cams / frames / res (width, height) / fps; motion: walk | wave | squat | path to a .bvh file;
    seed: random seed (shape, cameras, background, noise); shape_sigma: spread of the sampled shape
    (b ~ N(0, shape_sigma^2), clipped to +-2.5); distortion: realistic lens distortion (else none);
    noise: sensor noise standard deviation (0-255); jpeg_quality: image compression.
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


# ------------------------------------------------------------------ motions
def _limb_signs(asset: BodyAsset, roles, shape) -> dict:
    """Sign of the local-z rotation that lowers each arm (the rest pose may be an A or T pose)."""
    signs = {}
    for chain in roles.arms:
        s, e = chain[0], chain[1]
        pose = np.zeros((asset.n_joints, 3))
        pose[s, 2] = 0.2
        _, jp = asset.evaluate(shape, pose)
        _, j0 = asset.evaluate(shape)
        signs[s] = 1.0 if jp[e, 2] < j0[e, 2] else -1.0
    return signs


def _arm_drop(asset: BodyAsset, chain, shape, target_deg: float = 8.0) -> float:
    """Angle (rad) bringing the upper arm of ``chain`` from its rest direction to ``target_deg`` from vertical."""
    _, j = asset.evaluate(shape)
    d = j[chain[1]] - j[chain[0]]
    ang = np.degrees(np.arccos(np.clip(-d[2] / np.linalg.norm(d), -1, 1)))
    return np.radians(max(0.0, ang - target_deg))


def procedural_motion(asset: BodyAsset, name: str, frames: int, fps: float, shape: np.ndarray, rng: np.random.Generator):
    """Poses (F, J, 3) and root translations (F, 3) of a built-in motion, feet on the floor (Z = 0)."""
    if name not in MOTIONS:
        raise ValueError(f"unknown motion {name!r}; expected one of {', '.join(MOTIONS)} or a .bvh file")
    roles = skeleton_roles(asset)
    J = asset.n_joints
    t = np.arange(frames) / fps
    poses = np.zeros((frames, J, 3))
    signs = _limb_signs(asset, roles, shape)
    heading0 = rng.uniform(-np.pi, np.pi)
    phase = rng.uniform(0, 2 * np.pi)
    limits = asset.joint_dof_limits.astype(np.float64)
    root = roles.spine[0]
    path = np.zeros((frames, 2))
    heading = np.full(frames, heading0)
    tilt = np.zeros(frames)
    if name == "walk":
        w = 2 * np.pi * rng.uniform(0.8, 1.0) * t + phase  # strides per second
        for k, chain in enumerate(roles.legs):
            ph = w + np.pi * k
            poses[:, chain[0], 0] = 0.35 * np.sin(ph)
            poses[:, chain[1], 0] = -0.55 * np.clip(np.sin(ph + 1.2), 0, None) - 0.08
        for k, chain in enumerate(roles.arms):
            ph = w + np.pi * (1 - k)  # each arm swings against the leg of its side
            poses[:, chain[0], 2] = signs[chain[0]] * _arm_drop(asset, chain, shape, 12.0)
            poses[:, chain[0], 0] = 0.35 * np.sin(ph)
            poses[:, chain[1], 0] = 0.35 + 0.2 * np.sin(ph)
        turn = rng.choice([-1.0, 1.0]) * rng.uniform(0.3, 0.6)  # rad/s
        heading = heading0 + turn * t
        speed = rng.uniform(0.5, 0.8)
        fwd = np.stack([np.sin(heading), -np.cos(heading)], axis=1)  # the subject faces -Y at heading 0
        path = np.cumsum(fwd * speed / fps, axis=0)
        path -= path.mean(axis=0)
    elif name == "wave":
        w = 2 * np.pi * rng.uniform(0.8, 1.2) * t + phase
        raise_amt = np.clip(t / 0.6, 0, 1)
        for k, chain in enumerate(roles.arms):
            sh, el = chain[0], chain[1]
            if k == 0:
                poses[:, sh, 2] = -signs[sh] * 1.1 * raise_amt
                poses[:, sh, 0] = 0.3 * raise_amt
                poses[:, el, 0] = raise_amt * (1.0 + 0.45 * np.sin(w))
                if len(chain) > 2:
                    poses[:, chain[2], 0] = 0.3 * raise_amt * np.sin(w)
            else:
                poses[:, sh, 2] = signs[sh] * _arm_drop(asset, chain, shape, 10.0)
                poses[:, el, 0] = 0.25
        for k, chain in enumerate(roles.legs):
            poses[:, chain[0], 2] = 0.08 if k == 0 else -0.08
        heading = heading0 + 0.35 * np.sin(2 * np.pi * 0.3 * t)
    else:  # squat: hips and knees bend, arms reach forward, the trunk tilts forward
        depth = 0.5 - 0.5 * np.cos(2 * np.pi * rng.uniform(0.4, 0.6) * t)
        for chain in roles.legs:
            poses[:, chain[0], 0] = 1.3 * depth
            poses[:, chain[1], 0] = -1.9 * depth
            if len(chain) > 2:
                poses[:, chain[2], 0] = 0.45 * depth
        for chain in roles.arms:
            poses[:, chain[0], 0] = 1.2 * depth
            poses[:, chain[0], 2] = signs[chain[0]] * _arm_drop(asset, chain, shape, 15.0) * (1 - depth)
            poses[:, chain[1], 0] = 0.2
        if len(roles.spine) > 2:
            poses[:, roles.spine[1], 0] = 0.25 * depth
        heading = heading0 + 0.2 * t
        tilt = 0.45 * depth
    poses = np.clip(poses, limits[None, :, :, 0], limits[None, :, :, 1])
    # world rotation: heading about +Z, then the forward tilt about the subject's left-right (+X) axis
    rz = rodrigues(np.stack([np.zeros(frames), np.zeros(frames), heading], axis=1))
    rx = rodrigues(np.stack([-tilt, np.zeros(frames), np.zeros(frames)], axis=1))
    rot = np.stack([cv2.Rodrigues(a @ b)[0].ravel() for a, b in zip(rz, rx)])
    poses[:, root] = rot @ _orthonormal(asset.joint_orientations[root])  # pose[root] = O^T w (rows)
    trans = np.zeros((frames, 3))
    trans[:, :2] = path
    verts, _ = asset.evaluate(np.broadcast_to(shape, (frames, shape.size)), poses, trans)
    trans[:, 2] -= verts[..., 2].min(axis=1)  # feet on the floor
    return poses, trans


def _orthonormal(m: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(np.asarray(m, dtype=np.float64))
    return u @ vt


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

    def render(self, vertices: np.ndarray, colours: np.ndarray, light: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, tuple]]:
        """Per camera: (shaded BGR float32 patch, bool mask patch, (x0, y0, x1, y1) box) of the body."""
        o3d = self.o3d
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(self.faces))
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
def synth_sequence(asset: BodyAsset, out_dir: str | Path, config: SynthConfig = SynthConfig(), shape: np.ndarray | None = None,
                   overwrite: bool = False, progress: bool = False) -> Path:
    """Render a synthetic sequence into ``out_dir`` (created; must be empty unless ``overwrite``)."""
    out = Path(out_dir)
    if config.cams < 1 or config.frames < 1:
        raise ValueError(f"need at least one camera and one frame (got cams={config.cams}, frames={config.frames})")
    w, h = config.res
    if w < 32 or h < 32:
        raise ValueError(f"resolution {w}x{h} is too small")
    if out.exists() and not out.is_dir():
        raise OutputError(f"the output folder {out} is a file, expected a folder")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise OutputError(f"{out} exists and is not empty; refusing to overwrite it (pass overwrite / --overwrite)")
    make_dir(out)
    rng = np.random.default_rng(config.seed)
    b = sample_shape(asset, rng, config.shape_sigma) if shape is None else np.asarray(shape, dtype=np.float64)
    if str(config.motion).lower().endswith(".bvh"):
        from .retarget import retarget_bvh

        poses, trans = retarget_bvh(asset, config.motion, config.frames, config.fps, b)
        frames = poses.shape[0]
    else:
        poses, trans = procedural_motion(asset, config.motion, config.frames, config.fps, b, rng)
        frames = config.frames
    cams = make_rig(config.cams, config.res, rng, config.distortion, target=np.array([*trans[:, :2].mean(axis=0), 0.95]))
    colours = part_colours(asset, rng)
    light = np.array([rng.uniform(-0.4, 0.4), rng.uniform(-0.6, -0.2), 1.0])
    light /= np.linalg.norm(light)
    backgrounds = [cluttered_background(config.res, rng) for _ in cams]
    renderer = Renderer(cams, asset.faces)
    verts, joints = asset.evaluate(np.broadcast_to(b, (frames, b.size)), poses, trans)

    for sub in ("images", "masks"):
        for c in cams:
            (out / sub / c.name).mkdir(parents=True, exist_ok=True)
    (out / "background").mkdir(exist_ok=True)
    enc = [int(cv2.IMWRITE_JPEG_QUALITY), int(config.jpeg_quality)]
    for c, bg in zip(cams, backgrounds):
        noisy = np.clip(bg + rng.normal(0, config.noise, bg.shape), 0, 255).astype(np.uint8)
        write_bytes(out / "background" / f"{c.name}.jpg", cv2.imencode(".jpg", noisy, enc)[1].tobytes(), overwrite)
    iterator = range(frames)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc="render", unit="frame")
    for i in iterator:
        for c, bg, (shade, hit, box) in zip(cams, backgrounds, renderer.render(verts[i], colours, light)):
            img = bg.astype(np.float32)
            mask = np.zeros((h, w), np.uint8)
            x0, y0, x1, y1 = box
            if hit.size:
                patch = img[y0:y1, x0:x1]
                patch[hit] = shade[hit]
                mask[y0:y1, x0:x1][hit] = 255
            # slight optical blur and sensor noise, then JPEG
            img = cv2.GaussianBlur(img, (0, 0), 0.6)
            img = np.clip(img + rng.normal(0, config.noise, img.shape), 0, 255).astype(np.uint8)
            write_bytes(out / "images" / c.name / f"{i:06d}.jpg", cv2.imencode(".jpg", img, enc)[1].tobytes(), overwrite)
            write_bytes(out / "masks" / c.name / f"{i:06d}.png", cv2.imencode(".png", mask)[1].tobytes(), overwrite)
    write_easymocap(cams, out, overwrite)
    with atomic_path(out / "gt.npz", overwrite) as tmp:
        np.savez_compressed(
            tmp, vertices=verts.astype(np.float32), faces=asset.faces.astype(np.int32), joints=joints.astype(np.float32),
            joint_names=np.asarray(asset.joint_names, dtype=str), poses=poses, translations=trans, shape=b,
            stature_m=np.float64(stature(asset, b)),
        )
    meta = {"cams": [c.name for c in cams], "frames": int(frames), "fps": float(config.fps), "res": [w, h],
            "motion": str(config.motion), "seed": int(config.seed), "stature_m": stature(asset, b),
            "asset": {"name": asset.metadata.get("name"), "checksum": asset.metadata.get("checksum")},
            "config": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(config).items()}}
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
