"""``TrackConfig``: every setting of ``statbody track`` in one record (the per-frame fit's own settings in
its ``fit`` field, ``FitConfig``; the segmentation's in ``silhouette``, ``SilhouetteConfig``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from .distance import METHODS as DISTANCE_METHODS
from .fit import FitConfig
from .silhouette import SilhouetteConfig

CONTOURS = ("silhouette", "levelset")
BACKGROUNDS = ("auto", "median", "mog2")


@dataclass(frozen=True)
class TrackConfig:
    """Settings of ``track_sequence``.

    dof: DOF preset (``paper`` | ``full`` | comma list of joints).
    shape: estimate the shape (the one owner of this switch; the tracker passes it to each fit).
    distance: ``chamfer`` (OpenCV 5x5 chamfer EDT, the fastest; within 0.1 px of the exact distance near
        the contour) | ``edt`` (exact, OpenCV) | ``fmm`` (scikit-fmm).
    contour: ``silhouette`` | ``levelset`` (level-set refined silhouettes).
    cameras: names to use (None = all calibrated cameras with images).
    background: ``auto`` (the sequence's ``background/`` images, else a temporal median), ``median`` or
        ``mog2`` (estimated from ``background_frames`` sampled frames).
    background_frames: frames sampled to estimate a background.
    freeze_shape_after: stop updating the shape after this many frames (None = never).
    init_iterations: fit steps of each first-frame start; init_headings: headings tried at the first frame;
        init_candidates: the best this many of them (distinct by > 30 degrees) are fitted with the shape.
        init_leg_search: then each candidate's legs are searched too (``arms.search_legs``).
    legs_unseen: in a fit with shape, the leg contours of a camera whose silhouette ends above the feet of
        the expected body while another camera's reaches them are left out (``tracking.unseen``).
    lost_px: a frame whose mean contour error exceeds this (px) is flagged "poor".
    reinit_after: this many poor frames in a row re-initialise (the search competes with the tracked fit);
        reinit_backoff_max: each attempt that leaves the track poor doubles the streak the next one
        needs, up to this many frames.
    recheck_every: every this many frames the fit's silhouette overlap is checked (0 = never) and, when
        it is worse than ``recheck_rise`` times the best of the last 8 checks, the arms are re-searched:
        each variant fitted for ``recheck_screen`` steps, the best per arm for the rest of
        ``recheck_iterations``; otherwise an arm more than ``recheck_outside`` of whose drawn pixels lie
        outside the silhouettes is searched alone (1 = never).
    orientation_margin: the front/back test (``orientation.Orientation``): a hypothesis whose silhouette
        mismatch (``arms.silhouette_mismatch``: wrong pixels over observed pixels) is lower than the
        other's by more than this wins at once; closer, a rival window opens.
    orientation_legs_margin: the same for the legs exchanged, which is decided at once (no rival window):
        it replaces the fit when its mismatch is lower by more than this.
    orientation_window: frames the depth-reflected rival is tracked beside the fit at most (0 = none).
    orientation_evidence: the summed mismatch difference over a window that decides it early.
    orientation_check_every: every this many frames (and whenever the arm check finds the overlap worse)
        the fit's alternatives are tested (0 = only at initialisation and when the overlap got worse).
    orientation_iterations: fit steps of a test; orientation_screen: of these, the steps every
        alternative (the reflection, the legs exchanged) gets before the better one gets the rest.
    refine: the offline refinement pass after the last frame (``tracking.refine``: the per-frame fits
        smoothed over the sequence with a constant-acceleration prior and joint limits, robust to single
        bad frames; one shape, the final estimate, for every frame); the files then hold the refined motion, and
        ``track.npz`` the per-frame fits as ``raw_*``. Off: the per-frame results as a live tracker has them.
    refine_cutoff_hz: half-power frequency of the refinement's smoothing (Hz at the capture rate).
    refine_outlier: scale of the refinement's Cauchy weights (robust standard deviations).
    refine_iterations: reweighting passes of the refinement.
    refine_max_turn_dps, refine_excursion_s: the refinement leaves out heading excursions: runs of at most
        this many seconds entered and left by a heading change faster than this (deg/s) between two fits.
    velocity: constant-velocity prediction factor (0 = the previous frame).
    shape_memory: per-frame decay of the accumulated shape information.
    margin_px: distance-field margin around the person (px).
    roi_margin_px: each camera's silhouette is looked for first in the previous frame's box grown by
        this (the motion to expect between frames; the whole image when the person is not found well
        inside it; 0 = always the whole image).
    max_frames: stop after this many frames (None = all).
    fps: capture frame rate for the BVH/USD exports (default: the videos' rate, else 30).
    overlays: write overlay images.
    fit: the per-frame optimisation's settings; silhouette: the segmentation's.
    """

    dof: str = "paper"
    shape: bool = True
    distance: str = "chamfer"
    contour: str = "silhouette"
    cameras: tuple[str, ...] | None = None
    background: str = "auto"
    background_frames: int = 30
    freeze_shape_after: int | None = None
    init_iterations: int = 30
    init_headings: int = 8
    init_candidates: int = 3
    init_leg_search: bool = True
    legs_unseen: bool = True
    lost_px: float = 5.0
    reinit_after: int = 3
    reinit_backoff_max: int = 48
    recheck_every: int = 4
    recheck_rise: float = 1.25
    recheck_iterations: int = 5
    recheck_screen: int = 2
    recheck_outside: float = 0.1
    orientation_margin: float = 0.1
    orientation_legs_margin: float = 0.025
    orientation_window: int = 15
    orientation_evidence: float = 0.3
    orientation_check_every: int = 8
    orientation_iterations: int = 10
    orientation_screen: int = 3
    refine: bool = True
    refine_cutoff_hz: float = 8.0
    refine_outlier: float = 2.5
    refine_iterations: int = 3
    refine_max_turn_dps: float = 1200.0
    refine_excursion_s: float = 0.3
    velocity: float = 0.8
    shape_memory: float = 0.9
    margin_px: int = 32
    roi_margin_px: int = 32
    max_frames: int | None = None
    fps: float | None = None
    overlays: bool = False
    fit: FitConfig = field(default_factory=FitConfig)
    silhouette: SilhouetteConfig = field(default_factory=SilhouetteConfig)

    def __post_init__(self):
        if self.contour not in CONTOURS:
            raise ValueError(f"unknown contour mode {self.contour!r}; expected one of {', '.join(CONTOURS)}")
        if self.background not in BACKGROUNDS:
            raise ValueError(f"unknown background mode {self.background!r}; expected one of {', '.join(BACKGROUNDS)}")
        if self.recheck_rise < 1.0:
            raise ValueError(f"recheck_rise must be >= 1 (1 = search at every check), not {self.recheck_rise}")
        if self.recheck_every < 0:
            raise ValueError(f"recheck_every must be >= 0 (0 = never), not {self.recheck_every}")
        if self.max_frames is not None and self.max_frames < 1:
            raise ValueError(f"max_frames must be at least 1 (None = all frames), not {self.max_frames}")
        if self.distance not in DISTANCE_METHODS:
            raise ValueError(f"unknown distance method {self.distance!r}; expected one of {', '.join(DISTANCE_METHODS)}")
