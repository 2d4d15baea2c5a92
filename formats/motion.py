"""Checks shared by the motion writers (USD animation, BVH): one body motion as arrays."""

from __future__ import annotations

import numpy as np

from .asset import BodyAsset


def motion_arrays(asset: BodyAsset, translations, poses, shapes, fps: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validated float64 copies of a motion: translations (F, 3) m, poses (F, J, 3) axis-angle radians,
    shapes (F, t) sigma (a (t',) or (F, t') input is broadcast over frames and zero-padded to t).

    Raises ValueError naming the array whose shape or values are wrong.
    """
    poses = np.asarray(poses, dtype=np.float64)
    translations = np.asarray(translations, dtype=np.float64)
    F = poses.shape[0] if poses.ndim == 3 else -1
    if poses.shape != (F, asset.n_joints, 3) or F < 1:
        raise ValueError(f"poses must have shape (frames, {asset.n_joints}, 3), got {poses.shape}")
    if translations.shape != (F, 3):
        raise ValueError(f"translations must have shape ({F}, 3) for {F} frames, got {translations.shape}")
    shapes = np.asarray(shapes, dtype=np.float64)
    if shapes.ndim == 1:
        shapes = np.broadcast_to(shapes, (F, shapes.shape[0]))
    if shapes.ndim != 2 or shapes.shape[0] != F:
        raise ValueError(f"shapes must have shape (t,) or ({F}, t), got {shapes.shape}")
    if shapes.shape[1] > asset.n_components:
        raise ValueError(f"shapes have {shapes.shape[1]} parameters but the asset has {asset.n_components} components")
    for name, a in (("poses", poses), ("translations", translations), ("shapes", shapes)):
        if not np.isfinite(a).all():
            raise ValueError(f"{name} contain {int((~np.isfinite(a)).sum())} NaN or inf value(s)")
    if not (np.isfinite(fps) and fps > 0):
        raise ValueError(f"fps must be a positive number, got {fps}")
    full = np.zeros((F, asset.n_components))
    full[:, : shapes.shape[1]] = shapes
    return translations.copy(), poses.copy(), full
