"""Camera frames of a sequence folder: ``images/<cam>/*.jpg|png`` or one video per camera ``<cam>.mp4``.

Frames are matched by index across cameras (the n-th file in name order, or the n-th video frame).
A camera whose files run out, whose video ends early or whose file cannot be decoded yields ``None``
with a message for that frame instead of stopping the sequence; a video that cannot be opened at all
leaves its camera with a ``problem`` (``tracking.rig`` then tracks without that camera). Every input is
untrusted: decoding goes through OpenCV only.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".m4v")


class CameraFrames:
    """The frames of one camera: an ordered image list or a video (read sequentially). ``problem``: why the
    camera has no frames at all (a video that cannot be opened), else None."""

    def __init__(self, name: str, files: list[Path] | None = None, video: Path | None = None):
        self.name = name
        self.files = files
        self.video = video
        self.problem: str | None = None
        self._cap = None
        self._next = 0
        self._ended = False
        self._count = 0
        if video is not None:
            cap = cv2.VideoCapture(str(video))
            if not cap.isOpened():
                self.problem = f"cannot open the video {video} (not a readable video file)"
                self._ended = True
                return
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            self._count = max(n, 0)
            self._cap = cap

    @property
    def source(self) -> str:
        return str(self.video if self.video is not None else (self.files[0].parent if self.files else ""))

    def __len__(self) -> int:
        return len(self.files) if self.files is not None else self._count

    def read(self, index: int) -> tuple[np.ndarray | None, str | None]:
        """(image (H, W, 3) uint8 BGR, None) or (None, message) for frame ``index``."""
        if self.files is not None:
            if index >= len(self.files):
                return None, f"{self.name}: no frame {index} (the camera has {len(self.files)} images)"
            path = self.files[index]
            try:
                data = np.fromfile(path, dtype=np.uint8)
            except OSError as exc:
                return None, f"{self.name}: cannot read {path.name} ({exc.strerror})"
            img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
            if img is None:
                return None, f"{self.name}: {path.name} is not a decodable image (corrupt or empty file)"
            return img, None
        if self._ended:
            return None, f"{self.name}: the video {self.video.name} ended before frame {index}"
        if index < self._next:  # rewind (only needed for a second pass)
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, index)
            self._next = index
        while self._next < index:
            if not self._cap.grab():
                self._ended = True
                return None, f"{self.name}: the video {self.video.name} ended before frame {index}"
            self._next += 1
        ok, img = self._cap.read()
        self._next += 1
        if not ok or img is None:
            self._ended = True
            return None, f"{self.name}: the video {self.video.name} ended before frame {index}"
        return img, None

    def rewind(self) -> None:
        if self._cap is not None:
            self._cap.set(cv2.CAP_PROP_POS_FRAMES, 0)
            self._next = 0
            self._ended = False

    def close(self) -> None:
        if self._cap is not None:
            self._cap.release()


@dataclass
class SequenceFrames:
    """All cameras' frames of a sequence; ``count`` = the longest camera's frame count."""

    cameras: dict[str, CameraFrames]

    @property
    def count(self) -> int:
        return max((len(c) for c in self.cameras.values()), default=0)

    def read(self, index: int) -> tuple[dict[str, np.ndarray | None], list[str]]:
        images, messages = {}, []
        for name, cam in self.cameras.items():
            img, msg = cam.read(index)
            images[name] = img
            if msg:
                messages.append(msg)
        return images, messages

    def close(self) -> None:
        for c in self.cameras.values():
            c.close()


def list_camera_sources(seq_dir: str | Path) -> dict[str, CameraFrames]:
    """Cameras found in ``seq_dir``: ``images/<cam>/`` folders, then ``<cam>.<video>`` or ``videos/<cam>.<video>``."""
    seq_dir = Path(seq_dir)
    found: dict[str, CameraFrames] = {}
    img_root = seq_dir / "images"
    if img_root.is_dir():
        for d in sorted(p for p in img_root.iterdir() if p.is_dir()):
            files = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
            if files:
                found[d.name] = CameraFrames(d.name, files=files)
    for root in (seq_dir / "videos", seq_dir):
        if not root.is_dir():
            continue
        for p in sorted(root.iterdir()):
            if p.suffix.lower() in VIDEO_SUFFIXES and p.is_file() and p.stem not in found:
                found[p.stem] = CameraFrames(p.stem, video=p)
    return found


def find_background(seq_dir: str | Path, camera: str) -> Path | None:
    """``background/<cam>.<image>`` if present."""
    d = Path(seq_dir) / "background"
    if not d.is_dir():
        return None
    for suffix in IMAGE_SUFFIXES:
        p = d / f"{camera}{suffix}"
        if p.is_file():
            return p
    return None


def read_image(path: Path) -> np.ndarray:
    """Decode an image file (H, W, 3) uint8 BGR; ValueError naming the file when it is not an image."""
    img = cv2.imdecode(np.fromfile(path, dtype=np.uint8), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: not a decodable image")
    return img
