"""3D thin-plate spline warps between point sets (scipy ``RBFInterpolator``, kernel r^2 log r).

``f(x) = sum_i w_i phi(|x - c_i|) + A x + b`` maps control points ``c_i`` (n, 3) onto targets (n, 3),
Tarumi et al.'s eq. 1-9. ``smoothing`` (scalar or one value per control point, in the units of the
coordinates squared over the kernel scale) trades exact interpolation for a smoother warp: noisy control
points then do not fold the mesh. Zero smoothing interpolates exactly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import RBFInterpolator


@dataclass(frozen=True)
class ThinPlateSpline:
    """A fitted warp; call it on (k, 3) points to get (k, 3) warped points."""

    interpolator: RBFInterpolator
    n_controls: int

    def __call__(self, points: np.ndarray) -> np.ndarray:
        return self.interpolator(np.asarray(points, dtype=np.float64))


def fit_tps(controls: np.ndarray, targets: np.ndarray, smoothing: float | np.ndarray = 0.0) -> ThinPlateSpline:
    """Thin-plate spline taking ``controls`` (n, 3) to ``targets`` (n, 3), with an affine part.

    ``smoothing``: scalar or (n,) per control point (larger = that point is followed more loosely).
    Needs n >= 4 points not all in one plane; raises ValueError otherwise.
    """
    controls = np.asarray(controls, dtype=np.float64)
    targets = np.asarray(targets, dtype=np.float64)
    if controls.shape != targets.shape or controls.ndim != 2 or controls.shape[1] != 3:
        raise ValueError(f"controls {controls.shape} and targets {targets.shape} must both be (n, 3)")
    if len(controls) < 4:
        raise ValueError(f"a 3D thin-plate spline needs at least 4 control points, got {len(controls)}")
    try:
        interp = RBFInterpolator(controls, targets, kernel="thin_plate_spline", degree=1, smoothing=smoothing)
    except (ValueError, np.linalg.LinAlgError) as exc:
        raise ValueError(f"thin-plate spline fit failed ({exc}); are the control points coplanar or repeated?") from None
    return ThinPlateSpline(interp, len(controls))
