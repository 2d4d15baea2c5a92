"""The landmark correction of ``statbody fit``: the fit's systematic landmark error, learnt at build time.

A model fit puts a landmark where the model's mean places it relative to the surface around it; on a smooth
abdomen, shoulder or hip nothing on the scan says otherwise, so where the model is biased the fitted landmark
is too (out of sample, the dev set's fitted acromia sit a mean 4 mm inwards, the omphalion 3 mm low,
docs/fit.md). The build measures that bias on its own training scans: each is fitted without its landmarks
(``statbody fit``), and the hand-placed landmark minus the fitted one is expressed in the **rest frame of the
body at the landmark** (the blended skinning rotation there, and the fit's placement and scale: a
displacement that turns and scales with the body part, so one mean serves any posture, heading or size).
The mean over the training scans is the asset's ``landmark_offsets`` (L, 3), metres. ``fit`` adds it, posed
the same way, to every landmark it reads from the registration, and puts the result back on the registration's
surface.

The hand and toe tips get no offset: ``fit`` finds them on the scan itself (``shapemodel.extremal``).

API::

    frames = landmark_frames(asset, jac, shape, pose, rotation)          # (L, 3, 3)
    offsets = mean_offsets(asset, [(result, hand_placed_canonical), ...])  # (L, 3) metres, rest frame
    corrected = apply_offsets(asset, jac, result_like, landmarks, surface)  # (L, 3)
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

import numpy as np

from formats.asset import BodyAsset
from formats.jacobian import PosedJacobians

from .extremal import RULES, SIDES

# landmarks the fit finds on the scan (extremal points): never corrected
SCAN_FOUND = tuple(pattern.format(s=s) for pattern in RULES for s in SIDES)


def landmark_frames(asset: BodyAsset, jac: PosedJacobians, shape: np.ndarray, pose: np.ndarray,
                    rotation: np.ndarray) -> np.ndarray:
    """(L, 3, 3) the rotation of the posed body at each landmark, canonical frame: ``rotation`` (3, 3, the
    fit's placement) times the blended skinning rotation of the landmark's triangle (barycentric mean of its
    vertices', made orthonormal). Column c is the rest frame's axis c (asset x left, y back, z up) there."""
    faces = asset.faces[asset.landmark_faces].astype(np.int64)  # (L, 3)
    posed = jac.pose(shape, pose, faces.ravel())
    blended = posed.blended_rot.reshape(len(faces), 3, 3, 3)
    m = np.einsum("lc,lcab->lab", asset.landmark_barycentrics.astype(np.float64), blended)
    u, _, vt = np.linalg.svd(m)
    return np.asarray(rotation, np.float64) @ (u @ vt)


def local_offsets(frames: np.ndarray, scale: float, fitted: np.ndarray, target: np.ndarray) -> np.ndarray:
    """(L, 3) ``target - fitted`` (canonical metres, (L, 3) each) in the landmarks' rest frames (``frames``
    (L, 3, 3)), divided by the fit's ``scale``."""
    return np.einsum("lba,lb->la", frames, np.asarray(target, np.float64) - fitted) / scale


def mean_offsets(asset: BodyAsset, pairs: Iterable[tuple[object, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """The mean rest-frame offset (L, 3) metres of hand-placed minus fitted landmarks over ``pairs`` of
    (``scanfit.FitResult``, hand-placed landmarks (L, 3) canonical metres, the asset's landmark order; NaN
    rows for missing ones), zero for the scan-found tips (``SCAN_FOUND``); and the per-scan offsets (n, L, 3).
    Landmarks missing on every scan get zero."""
    jac = PosedJacobians(asset)
    per_scan = []
    for r, hand in pairs:
        frames = landmark_frames(asset, jac, r.shape, r.pose, r.rotation)
        per_scan.append(local_offsets(frames, r.scale, r.landmarks_canonical, hand))
    per_scan = np.stack(per_scan) if per_scan else np.full((0, len(asset.landmark_names), 3), np.nan)
    seen = np.isfinite(per_scan).all(axis=2)  # (n, L)
    total = np.where(seen[:, :, None], per_scan, 0.0).sum(axis=0)
    mean = total / np.maximum(seen.sum(axis=0), 1)[:, None]
    mean[np.isin([str(n) for n in asset.landmark_names], SCAN_FOUND)] = 0.0
    return mean, per_scan


def apply_offsets(asset: BodyAsset, jac: PosedJacobians, shape: np.ndarray, pose: np.ndarray, rotation: np.ndarray,
                  scale: float, landmarks: np.ndarray, surface) -> np.ndarray:
    """``landmarks`` (L, 3) canonical metres moved by the asset's ``landmark_offsets`` posed like the fitted
    body (``landmark_frames``, times ``scale``), then put on ``surface`` (a ``geometry.SurfaceQuery``: the
    registration) by its closest point. An asset without offsets returns ``landmarks`` unchanged."""
    if asset.landmark_offsets is None or not np.any(asset.landmark_offsets):
        return np.asarray(landmarks, np.float64)
    frames = landmark_frames(asset, jac, shape, pose, rotation)
    moved = landmarks + scale * np.einsum("lab,lb->la", frames, asset.landmark_offset_array)
    return surface.closest(moved).points


def training_choice(ids: list[str], max_scans: int) -> list[str]:
    """Up to ``max_scans`` of ``ids``, evenly spread over the sorted list (all of them when fewer)."""
    ids = sorted(ids)
    if max_scans <= 0 or not ids:
        return []
    if len(ids) <= max_scans:
        return ids
    return [ids[i] for i in np.unique(np.linspace(0, len(ids) - 1, max_scans).round().astype(int))]


def learn_offsets(asset: BodyAsset, registrations: dict, out_dir, config, mapper, progress: bool = False,
                  log=None) -> tuple[np.ndarray, dict]:
    """The asset's ``landmark_offsets`` from its training scans: each scan of ``registrations`` ({id:
    ``registration.ScanResult`` with hand-placed landmarks in the asset's order}) fitted with ``asset`` without its landmarks
    (``autofit.fit_scans`` into ``out_dir``, its cache making a rerun resume; ``config`` a ``FitConfig``), and
    the mean rest-frame offset of hand-placed minus fitted (:func:`mean_offsets`) over the fits of quality
    ``ok``. Returns (offsets (L, 3) float32 metres, info for metrics.json: the scans used and left out, and
    per landmark the mean offset and its standard error, mm)."""
    from dataclasses import replace

    from .autofit import fit_scans

    names = [str(n) for n in asset.landmark_names]
    scans = {sid: Path(r.scan_path) for sid, r in registrations.items()}
    run = fit_scans(scans, out_dir, asset, replace(config, use_landmarks=False, landmark_correction=False), mapper,
                    overwrite=True, progress=progress, log=log)
    left_out = {**{sid: f"fit failed: {msg}" for sid, msg in run.errors.items()},
                **{sid: "fit flagged: " + "; ".join(p) for sid, p in run.flagged.items()}}
    pairs, used = [], []
    for sid, r in sorted(run.results.items()):
        if sid in left_out:
            continue
        reg = registrations[sid]  # its landmarks_canonical: the landmark file's, in the asset's (= scheme) order
        hand_scan = reg.frame.from_canonical(reg.landmarks_canonical)  # scan frame: the fit's frame may differ
        pairs.append((r, r.frame.to_canonical(hand_scan)))
        used.append(sid)
    offsets, per_scan = mean_offsets(asset, pairs)
    n = max(len(used), 1)
    sem = np.nanstd(per_scan, axis=0, ddof=1) / np.sqrt(n) if len(used) > 1 else np.full((len(names), 3), np.nan)
    info = {"method": "training scans fitted without their landmarks; mean of hand-placed minus fitted, in the rest "
                      "frame of the body at the landmark (shapemodel.landmark_bias)",
            "scans": used, "left_out": left_out,
            "offset_mm": {nm: [round(float(x) * 1000, 2) for x in o] for nm, o in zip(names, offsets)},
            "standard_error_mm": {nm: [round(float(x) * 1000, 2) if np.isfinite(x) else None for x in s]
                                  for nm, s in zip(names, sem)}}
    return offsets.astype(np.float32), info
