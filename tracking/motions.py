"""Procedural motions of a statbody asset for simulated sequences, and where they face.

Each motion is joint angles (the asset's axis-angle pose, each joint in its rest frame, clipped to the
asset's ``joint_dof_limits``), a heading about +Z (the subject faces -Y at heading 0, its left is +X), a
floor path of the root and, for hops, a height above the floor; the body is then placed with its lowest
point on the floor (Z = 0) in every frame, plus that height. All curves are smooth in time (sines,
smoothsteps and ballistic flights), and the random draws make every seed a different performance:

- ``walk``: a turning walk with arm swing; ``wave``: one arm raised and waving; ``squat``;
- ``turn``: a full 360-degree turn in place, stepping, eased in and out;
- ``circle``: walking along a circle (radius 0.6-1.2 m) through the capture area, facing along it;
- ``hop``: two-footed hops (crouch, take-off, 8-20 cm flight, landing), in place or travelling a little;
- ``kick``: front kicks, alternating legs, arms out for balance, the trunk leaning back;
- ``cross``: both arms raised forward and crossed in front of the chest, opened again, repeatedly.

``face(...)`` turns a whole motion about the vertical through its mean position so that it starts
facing a given heading, or with its back to (``away``) or facing (``towards``) the cameras.
"""

from __future__ import annotations

import cv2
import numpy as np

from formats import BodyAsset, rodrigues

from .body import skeleton_roles

MOTIONS = ("walk", "wave", "squat", "turn", "circle", "hop", "kick", "cross")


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


def _smoothstep(s: np.ndarray) -> np.ndarray:
    """3 s^2 - 2 s^3 on [0, 1] (zero slope at both ends), clamped outside."""
    s = np.clip(s, 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def _gait(poses, roles, signs, drops, w: np.ndarray, amount=1.0) -> None:
    """Walking legs and counter-swinging arms at gait phase ``w`` (F,) rad, scaled by ``amount`` (F,) or scalar."""
    for k, chain in enumerate(roles.legs):
        ph = w + np.pi * k
        poses[:, chain[0], 0] = amount * 0.35 * np.sin(ph)
        poses[:, chain[1], 0] = amount * (-0.55 * np.clip(np.sin(ph + 1.2), 0, None)) - 0.08
    for k, chain in enumerate(roles.arms):
        ph = w + np.pi * (1 - k)  # each arm swings against the leg of its side
        poses[:, chain[0], 2] = signs[chain[0]] * drops[chain[0]]
        poses[:, chain[0], 0] = amount * 0.35 * np.sin(ph)
        poses[:, chain[1], 0] = 0.35 + amount * 0.2 * np.sin(ph)


def _forward(heading: np.ndarray) -> np.ndarray:
    """(F, 2) floor direction the subject faces at ``heading`` (F,) rad (-Y at 0)."""
    return np.stack([np.sin(heading), -np.cos(heading)], axis=1)


def procedural_motion(asset: BodyAsset, name: str, frames: int, fps: float, shape: np.ndarray, rng: np.random.Generator):
    """Poses (F, J, 3) and root translations (F, 3) of a built-in motion (module doc), feet on the floor."""
    if name not in MOTIONS:
        raise ValueError(f"unknown motion {name!r}; expected one of {', '.join(MOTIONS)} or a .bvh file")
    roles = skeleton_roles(asset)
    J = asset.n_joints
    t = np.arange(frames) / fps
    duration = max(frames / fps, 1e-6)
    poses = np.zeros((frames, J, 3))
    signs = _limb_signs(asset, roles, shape)
    heading0 = rng.uniform(-np.pi, np.pi)
    phase = rng.uniform(0, 2 * np.pi)
    limits = asset.joint_dof_limits.astype(np.float64)
    root = roles.spine[0]
    path = np.zeros((frames, 2))
    heading = np.full(frames, heading0)
    tilt = np.zeros(frames)
    lift = np.zeros(frames)
    if name == "walk":
        w = 2 * np.pi * rng.uniform(0.8, 1.0) * t + phase  # strides per second
        _gait(poses, roles, signs, {c[0]: _arm_drop(asset, c, shape, 12.0) for c in roles.arms}, w)
        turn = rng.choice([-1.0, 1.0]) * rng.uniform(0.3, 0.6)  # rad/s
        heading = heading0 + turn * t
        speed = rng.uniform(0.5, 0.8)
        path = np.cumsum(_forward(heading) * speed / fps, axis=0)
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
    elif name == "squat":  # hips and knees bend, arms reach forward, the trunk tilts forward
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
    elif name == "turn":  # a full turn in place, stepping while turning
        direction = rng.choice([-1.0, 1.0])
        ease = _smoothstep(t / max(duration - 1.0 / fps, 1e-6))
        heading = heading0 + direction * 2 * np.pi * ease
        rate = np.gradient(ease) * frames  # 0 at the ends, up to 1.5 (smoothstep's peak slope)
        w = 2 * np.pi * rng.uniform(1.4, 1.9) * t + phase
        for k, chain in enumerate(roles.legs):
            ph = w + np.pi * k
            step = np.clip(np.sin(ph), 0, None) * np.clip(rate, 0, 1)
            poses[:, chain[0], 0] = 0.35 * step
            poses[:, chain[1], 0] = -0.7 * step - 0.06
        for chain in roles.arms:
            poses[:, chain[0], 2] = signs[chain[0]] * _arm_drop(asset, chain, shape, rng.uniform(10.0, 25.0))
            poses[:, chain[1], 0] = rng.uniform(0.2, 0.6)
    elif name == "circle":  # walk along a circle through the capture area
        radius = rng.uniform(0.6, 1.2)
        speed = rng.uniform(0.6, 1.0)
        direction = rng.choice([-1.0, 1.0])  # +1 anticlockwise seen from above
        theta = rng.uniform(0, 2 * np.pi) + direction * speed * t / radius
        path = radius * np.stack([np.cos(theta), np.sin(theta)], axis=1)
        tangent = direction * np.stack([-np.sin(theta), np.cos(theta)], axis=1)
        heading = np.unwrap(np.arctan2(tangent[:, 0], -tangent[:, 1]))
        w = 2 * np.pi * speed / rng.uniform(1.1, 1.4) * t + phase  # stride (two steps) 1.1-1.4 m
        _gait(poses, roles, signs, {c[0]: _arm_drop(asset, c, shape, 12.0) for c in roles.arms}, w)
        path -= 0.5 * (path.min(axis=0) + path.max(axis=0))  # the part walked, centred in the area
    elif name == "hop":  # crouch, take off, fly, land; repeated
        rate = rng.uniform(1.4, 2.0)  # hops per second
        height = rng.uniform(0.08, 0.2)
        depth_amt = rng.uniform(0.6, 1.0)
        s = (rate * t + rng.uniform(0, 1)) % 1.0
        stance = 0.55  # share of a cycle on the floor
        u = np.clip((s - stance) / (1 - stance), 0, 1)
        flying = s >= stance
        lift = np.where(flying, 4 * height * u * (1 - u), 0.0)
        crouch = np.where(flying, 0.0, np.sin(np.pi * s / stance) ** 2) * depth_amt
        tuck = np.where(flying, np.sin(np.pi * u), 0.0)
        for chain in roles.legs:
            poses[:, chain[0], 0] = 0.7 * crouch + 0.25 * tuck
            poses[:, chain[1], 0] = -1.2 * crouch - 0.45 * tuck - 0.05
            if len(chain) > 2:
                poses[:, chain[2], 0] = 0.35 * crouch - 0.3 * tuck
        for chain in roles.arms:  # arms swing back in the crouch, forward and up in the flight
            drop = _arm_drop(asset, chain, shape, 15.0)
            poses[:, chain[0], 2] = signs[chain[0]] * drop
            poses[:, chain[0], 0] = -0.45 * crouch + 0.6 * tuck
            poses[:, chain[1], 0] = 0.3 + 0.3 * crouch
        travel = rng.uniform(0.0, 0.5)  # m/s forward, while flying
        heading = heading0 + rng.uniform(-0.3, 0.3) * t
        step = _forward(heading) * (travel * flying / fps)[:, None]
        path = np.cumsum(step, axis=0)
        path -= path.mean(axis=0)
        if len(roles.spine) > 2:
            poses[:, roles.spine[1], 0] = 0.3 * crouch
        tilt = 0.25 * crouch
    elif name == "kick":  # front kicks, legs alternating
        rate = rng.uniform(0.7, 1.0)  # kicks per second
        s = rate * t + rng.uniform(0, 1)
        k_idx = np.floor(s).astype(int) % 2
        u = s % 1.0
        up = np.sin(np.pi * _smoothstep(u / 0.8)) ** 2 * (u < 0.8)  # 0 -> 1 -> 0 over 80 % of a cycle
        extend = np.clip(np.sin(np.pi * (u - 0.2) / 0.45), 0, None) * (u > 0.2) * (u < 0.65)
        height = rng.uniform(1.0, 1.5)  # hip flexion at the top, rad
        for k, chain in enumerate(roles.legs):
            mine = (k_idx == k) * up
            poses[:, chain[0], 0] = height * mine
            poses[:, chain[1], 0] = -(1.3 * mine * (1 - extend)) - 0.08 * (1 - mine) - 0.05
            if len(chain) > 2:
                poses[:, chain[2], 0] = -0.3 * mine * extend
        for chain in roles.arms:
            poses[:, chain[0], 2] = signs[chain[0]] * _arm_drop(asset, chain, shape, 35.0)
            poses[:, chain[0], 0] = 0.2 * up
            poses[:, chain[1], 0] = 0.5
        heading = heading0 + rng.uniform(-0.2, 0.2) * t
        tilt = -0.15 * up
    else:  # cross: arms raised forward and crossed in front of the chest, then opened
        rate = rng.uniform(0.4, 0.7)  # cycles per second
        c = np.sin(np.pi * ((rate * t + rng.uniform(0, 0.3)) % 1.0)) ** 2  # 0 open .. 1 crossed
        upper = rng.integers(2)  # which forearm crosses above the other
        for k, chain in enumerate(roles.arms):
            sh = chain[0]
            drop = _arm_drop(asset, chain, shape, 10.0)
            poses[:, sh, 0] = c * (1.25 + (0.25 if k == upper else 0.0))
            poses[:, sh, 2] = signs[sh] * (drop * (1 - c) + c * (drop + 0.45))
            poses[:, chain[1], 0] = 0.25 + 0.55 * c
        for k, chain in enumerate(roles.legs):
            poses[:, chain[0], 2] = 0.06 if k == 0 else -0.06
        heading = heading0 + 0.3 * np.sin(2 * np.pi * rng.uniform(0.15, 0.3) * t)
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
    trans[:, 2] += lift
    return poses, trans


def _orthonormal(m: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(np.asarray(m, dtype=np.float64))
    return u @ vt


# ------------------------------------------------------------------ where a motion faces
def left_right_hips(asset: BodyAsset) -> tuple[int, int]:
    """(left, right) hip joints: the first joints of the leg chains, left = larger rest X."""
    legs = skeleton_roles(asset).legs
    rest = asset.joints_of(asset.mean_vertices.astype(np.float64))
    a, b = legs[0][0], legs[1][0]
    return (a, b) if rest[a, 0] > rest[b, 0] else (b, a)


def facing_heading(joints: np.ndarray, left: int, right: int) -> np.ndarray:
    """(F,) heading (rad about +Z; 0 = facing -Y) of posed joints (F, J, 3): the floor direction of
    ``lateral x up`` with lateral = joint ``left`` - joint ``right`` (the hips)."""
    lat = joints[:, left] - joints[:, right]
    return np.arctan2(lat[:, 1], lat[:, 0])  # forward (lat_y, -lat_x) at heading h is (sin h, -cos h)


def face(asset: BodyAsset, poses: np.ndarray, trans: np.ndarray, shape: np.ndarray, heading: float,
         ) -> tuple[np.ndarray, np.ndarray]:
    """The motion (poses (F, J, 3), translations (F, 3)) turned about the vertical through its mean root
    position so that its first frame faces ``heading`` (rad, 0 = -Y)."""
    _, joints = asset.evaluate(shape, poses[0], trans[0])
    now = float(facing_heading(joints[None], *left_right_hips(asset))[0])
    return yaw_motion(asset, poses, trans, shape, heading - now)


def yaw_motion(asset: BodyAsset, poses: np.ndarray, trans: np.ndarray, shape: np.ndarray, angle: float,
               ) -> tuple[np.ndarray, np.ndarray]:
    """The motion turned by ``angle`` (rad) about +Z through its mean root position (feet stay on the floor)."""
    roles = skeleton_roles(asset)
    root = roles.spine[0]
    rest_root = asset.joints_of(asset.shaped_vertices(shape))[root]
    O = _orthonormal(asset.joint_orientations[root])
    Rz = rodrigues(np.array([0.0, 0.0, angle]))
    world = rodrigues(poses[:, root] @ O.T)  # pose[root] = O^T w  ->  w = O pose (rows: pose @ O^T)
    out = poses.copy()
    out[:, root] = np.stack([cv2.Rodrigues(Rz @ r)[0].ravel() for r in world]) @ O
    pivot = np.array([*(trans[:, :2] + rest_root[:2]).mean(axis=0), 0.0])
    p = trans + rest_root - pivot  # the root joint's world position, about the pivot
    t2 = p @ Rz.T + pivot - rest_root
    t2[:, 2] = trans[:, 2]
    return out, t2
