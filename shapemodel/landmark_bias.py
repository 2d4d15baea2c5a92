"""The landmark correction of ``statbody fit``: the fit's systematic landmark error, learnt at build time.

A model fit puts a landmark where the model's mean places it relative to the surface around it; on a smooth
abdomen, shoulder or hip nothing on the scan says otherwise, so where the model is biased the fitted landmark
is too (out of sample, the dev set's fitted acromia sit a mean 4 mm inwards, the omphalion 3 mm low,
docs/fit.md). The build measures that bias on its own training scans: each is fitted without its landmarks
(``statbody fit``), and the hand-placed landmark minus the fitted one is expressed in the **rest frame of the
body at the landmark** (the blended skinning rotation there, and the fit's placement and scale: a
displacement that turns and scales with the body part, so one mean serves any posture, heading or size).
The mean over the training scans is the asset's ``landmark_offsets`` (L, 3), metres. The scans are fitted
in folds, each by a model built from the other training scans (``shapemodel.build``), so the error measured
is the one of a scan the model has not seen: on the dev set, fitting the model to its own training scans
(in sample) finds the same directions but smaller errors (docs/fit.md, *Landmark correction*). ``fit`` adds
it, posed the same way, to the landmarks its second warp holds (so the registration follows them), or without
a second warp to the landmarks it reads from the registration, put back on its surface.

The hand and toe tips get no offset: ``fit`` finds them on the scan itself (``shapemodel.extremal``).

API::

    frames = landmark_frames(asset, jac, shape, pose, rotation)           # (L, 3, 3)
    per_scan = [scan_offsets(asset, jac, fit_result, hand_placed), ...]   # (L, 3) each, metres, rest frames
    offsets = mean_offsets(names, per_scan)                               # (L, 3), zero for the scan-found tips
    corrected = apply_offsets(asset, jac, shape, pose, rotation, scale, landmarks, surface)   # (L, 3)
    offsets, info = learn_offsets([(fold_model, {id: registration}), ...], out_dir, FitConfig(), mapper)
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from formats.asset import BodyAsset
from formats.jacobian import PosedJacobians

from .extremal import RULES, SIDES

MIN_SCANS = 5  # a build learns no correction from fewer training scans with hand-placed landmarks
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


def scan_offsets(asset: BodyAsset, jac: PosedJacobians, fit, hand_placed: np.ndarray) -> np.ndarray:
    """(L, 3) hand-placed minus fitted landmarks of one fit (``scanfit.FitResult`` of ``asset``; hand-placed
    (L, 3) canonical metres in the asset's order, NaN rows for missing ones) in the rest frames, metres."""
    frames = landmark_frames(asset, jac, fit.shape, fit.pose, fit.rotation)
    return local_offsets(frames, fit.scale, fit.landmarks_canonical, hand_placed)


def mean_offsets(names: list[str], per_scan: np.ndarray) -> np.ndarray:
    """(L, 3) mean of ``per_scan`` (n, L, 3) rest-frame offsets over the scans where each landmark is present
    (not NaN; zero where it is on none), zero for the scan-found tips (``SCAN_FOUND``)."""
    per_scan = np.asarray(per_scan, np.float64).reshape(-1, len(names), 3)
    seen = np.isfinite(per_scan).all(axis=2)  # (n, L)
    total = np.where(seen[:, :, None], per_scan, 0.0).sum(axis=0)
    mean = total / np.maximum(seen.sum(axis=0), 1)[:, None]
    mean[np.isin(names, SCAN_FOUND)] = 0.0
    return mean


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


def folds(ids: list[str], k: int) -> list[list[str]]:
    """``ids`` dealt round-robin into ``min(k, len(ids))`` folds (at least one)."""
    k = max(1, min(k, len(ids)))
    return [list(ids[f::k]) for f in range(k)]


def learn_offsets(groups: list[tuple[BodyAsset, dict]], out_dir, config, mapper, progress: bool = False,
                  log=None) -> tuple[np.ndarray, dict]:
    """``landmark_offsets`` from training scans: ``groups`` of (a model, {id: ``registration.ScanResult`` with
    hand-placed landmarks in the asset's order}); each group's scans are fitted with its model without their
    landmarks (``autofit.fit_scans`` into ``out_dir/fold<i>``, whose cache makes a rerun resume; ``config`` a
    ``FitConfig``), and the mean rest-frame offset of hand-placed minus fitted (:func:`scan_offsets`) is taken
    over the fits of quality ``ok``. Returns (offsets (L, 3) float32 metres, info for metrics.json: the scans
    used and left out, per landmark the mean offset and its standard error, and every scan's offsets, mm)."""
    from dataclasses import replace

    from .autofit import fit_scans

    names = [str(n) for n in groups[0][0].landmark_names]
    config = replace(config, use_landmarks=False, landmark_correction=False)
    per_scan, used, left_out = [], [], {}
    for i, (model, registrations) in enumerate(groups):
        scans = {sid: Path(r.scan_path) for sid, r in registrations.items()}
        run = fit_scans(scans, Path(out_dir) / f"fold{i}", model, config, mapper, overwrite=True, progress=progress,
                        log=log)
        left_out.update({sid: f"fit failed: {msg}" for sid, msg in run.errors.items()})
        left_out.update({sid: "fit flagged: " + "; ".join(p) for sid, p in run.flagged.items()})
        jac = PosedJacobians(model)
        for sid, r in sorted(run.results.items()):
            if sid in left_out:
                continue
            reg = registrations[sid]  # its landmarks_canonical: the landmark file's, in the asset's (= scheme) order
            hand_scan = reg.frame.from_canonical(reg.landmarks_canonical)  # scan frame: the fit's frame may differ
            per_scan.append(scan_offsets(model, jac, r, r.frame.to_canonical(hand_scan)))
            used.append(sid)
    per_scan = np.stack(per_scan) if per_scan else np.full((0, len(names), 3), np.nan)
    offsets = mean_offsets(names, per_scan)
    sem = (np.nanstd(per_scan, axis=0, ddof=1) / np.sqrt(len(used)) if len(used) > 1
           else np.full((len(names), 3), np.nan))
    sem[np.isin(names, SCAN_FOUND)] = 0.0
    info = {"method": f"training scans fitted without their landmarks, in {len(groups)} fold(s) (each by a model of "
                      "the other scans; one fold: by this model); mean of hand-placed minus fitted, in the rest frame "
                      "of the body at the landmark (shapemodel.landmark_bias)",
            "folds": len(groups), "scans": sorted(used), "left_out": left_out,
            "offset_mm": {nm: [round(float(x) * 1000, 2) for x in o] for nm, o in zip(names, offsets)},
            "standard_error_mm": {nm: [round(float(x) * 1000, 2) if np.isfinite(x) else None for x in e]
                                  for nm, e in zip(names, sem)},
            "per_scan_mm": {sid: {nm: [round(float(x) * 1000, 2) if np.isfinite(x) else None for x in o]
                                  for nm, o in zip(names, off)} for sid, off in zip(used, per_scan)}}
    return offsets.astype(np.float32), info
