"""Opening a sequence for tracking: its calibration matched to its frame sources by camera name, image
sizes checked, and one background per camera (the sequence's ``background/`` image, else estimated)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .cameras import Camera, load_calibration
from .config import TrackConfig
from .floorcheck import FloorCheck
from .frames import SequenceFrames, find_background, list_camera_sources, read_image
from .silhouette import median_background, mog2_background


@dataclass
class Rig:
    """Cameras to track with, their frames and backgrounds, the problems found while matching them, and
    the cameras' floor geometry for the cross-view shadow test (``FloorCheck``; None without one)."""

    cameras: list[Camera]
    frames: SequenceFrames
    backgrounds: dict[str, np.ndarray | None]
    warnings: list[str]
    floor: FloorCheck | None = None


def open_rig(seq_dir: Path, config: TrackConfig, rig_file: str | Path | None = None) -> Rig:
    """Calibration + frame sources of ``seq_dir`` matched by camera name (mismatches become warnings;
    no usable camera is an error)."""
    calib = load_calibration(seq_dir, rig_file)
    sources = list_camera_sources(seq_dir)
    warnings = []
    if not sources:
        raise ValueError(f"{seq_dir}: no camera images (expected images/<cam>/*.jpg|png or <cam>.mp4)")
    for name in sorted(set(sources) - set(calib)):
        warnings.append(f"camera {name} has images but no calibration; it is ignored")
    for name in [n for n in calib if n not in sources]:
        warnings.append(f"camera {name} is calibrated but has no images; it is ignored")
    names = [n for n in calib if n in sources]
    if config.cameras:
        unknown = [n for n in config.cameras if n not in calib]
        if unknown:
            raise ValueError(f"{seq_dir}: --cameras names unknown cameras {', '.join(unknown)}; calibrated: {', '.join(calib)}")
        missing = [n for n in config.cameras if n not in sources]
        if missing:
            raise ValueError(f"{seq_dir}: cameras {', '.join(missing)} have no images")
        names = [n for n in config.cameras]
    if not names:
        raise ValueError(f"{seq_dir}: no camera has both calibration and images (calibrated: {', '.join(calib)}; "
                         f"with images: {', '.join(sources)})")
    cams = []
    for n in names:
        cam = calib[n]
        first, msg = sources[n].read(0)
        sources[n].rewind()
        if first is not None:
            h, w = first.shape[:2]
            if cam.width == 0 or cam.height == 0:
                cam = cam.with_size(w, h)
            elif (w, h) != (cam.width, cam.height):
                warnings.append(f"camera {n}: images are {w}x{h} but the calibration says {cam.width}x{cam.height}; "
                                "frames of the wrong size are skipped")
        elif cam.width == 0:
            raise ValueError(f"{seq_dir}: camera {n} has no image size in its calibration and its first frame is unreadable ({msg})")
        cams.append(cam)
    frames = SequenceFrames({c.name: sources[c.name] for c in cams})
    backgrounds = {}
    for c in cams:
        path = find_background(seq_dir, c.name) if config.background == "auto" else None
        if path is not None:
            try:
                bg = read_image(path)
            except ValueError as exc:
                warnings.append(f"camera {c.name}: {exc}; estimating the background instead")
                bg = None
            if bg is not None and bg.shape[:2] != (c.height, c.width):
                warnings.append(f"camera {c.name}: background {path.name} is {bg.shape[1]}x{bg.shape[0]}, "
                                f"not {c.width}x{c.height}; estimating the background instead")
                bg = None
            backgrounds[c.name] = bg
        else:
            backgrounds[c.name] = None
    for c in cams:
        if backgrounds[c.name] is None:
            backgrounds[c.name] = estimate_background(frames.cameras[c.name], c, config)
            warnings.append(f"camera {c.name}: no background image; estimated one ({'mog2' if config.background == 'mog2' else 'temporal median'})")
    floor = FloorCheck(cams) if len(cams) > 1 else None
    return Rig(cams, frames, backgrounds, warnings, floor if floor is not None and floor.usable else None)


def estimate_background(source, cam: Camera, config: TrackConfig) -> np.ndarray:
    """Background of one camera from ``config.background_frames`` frames spread over the sequence."""
    n = len(source)
    idx = np.unique(np.linspace(0, max(n - 1, 0), min(config.background_frames, max(n, 1))).astype(int))
    frames = []
    for i in idx:
        img, _ = source.read(int(i))
        if img is not None and img.shape[:2] == (cam.height, cam.width):
            frames.append(img)
    source.rewind()
    if not frames:
        raise ValueError(f"camera {cam.name}: no readable frame to estimate a background from")
    return mog2_background(frames) if config.background == "mog2" else median_background(frames)
