"""The paper's simulated dataset, exactly as its Section 3.1 describes it.

Four coplanar fiducials start at the printed positions (mm). The pose at frame k is
``X_k = R_k X_0 + t_k``: the rotation follows the paper's first-order forward kinematics
``R_k = R_{k-1} + dt · Ω · R_{k-1}`` with ω = (0.001, 0.001, 0.001) rad/s, and the
translation starts at rest with a constant acceleration of (0.1, 0.1, 0.1) mm/s².
Gaussian noise of standard deviation (0.15, 0.15, 0.21) mm is added (the paper says
"variance"; its own raw MSE column shows these are standard deviations).
"""

from __future__ import annotations

import numpy as np

from .base import PAPER_NOISE_STD_MM, Scenario, measured

#: Initial fiducial positions, mm (the paper's fiducials 1 to 4).
PAPER_FIDUCIALS_MM = np.array(
    [
        [-180.0, 180.0, 1230.0],
        [170.0, -150.0, 1230.0],
        [50.0, -130.0, 1230.0],
        [70.0, -110.0, 1230.0],
    ]
)
#: Their centroid, and the array's own geometry: the fiducials about that centroid, mm.
PAPER_CENTRE_MM = PAPER_FIDUCIALS_MM.mean(axis=0)
PAPER_GEOMETRY_MM = PAPER_FIDUCIALS_MM - PAPER_CENTRE_MM
OMEGA_RAD_S = np.array([0.001, 0.001, 0.001])
ACCEL_MM_S2 = np.array([0.1, 0.1, 0.1])
#: Table 1 of the paper, per (fiducial, axis): MSE without KF, MSE with KF,
#: error variance without KF, error variance with KF (mm²).
PAPER_TABLE: dict[tuple[int, str], tuple[float, float, float, float]] = {
    (1, "X"): (2.1e-2, 3.33e-4, 2.09e-2, 2.47e-4),
    (1, "Y"): (2.24e-2, 2.51e-4, 2.24e-2, 2.41e-4),
    (1, "Z"): (4.49e-2, 4.87e-4, 4.49e-2, 4.39e-4),
    (2, "X"): (2.17e-2, 7.51e-4, 2.17e-2, 6.49e-4),
    (2, "Y"): (2.3e-2, 2.35e-4, 2.30e-2, 2.35e-4),
    (2, "Z"): (4.28e-2, 9.46e-4, 4.27e-2, 5.67e-4),
    (3, "X"): (2.28e-2, 8.07e-4, 2.28e-2, 7.22e-4),
    (3, "Y"): (2.25e-2, 4.23e-4, 2.25e-2, 4.2e-4),
    (3, "Z"): (4.32e-2, 8.44e-4, 4.32e-2, 7.62e-4),
    (4, "X"): (2.36e-2, 5.05e-4, 2.35e-2, 3.69e-4),
    (4, "Y"): (2.02e-2, 3.87e-4, 2.02e-2, 3.66e-4),
    (4, "Z"): (4.14e-2, 4.5e-4, 4.13e-2, 4.43e-4),
}

#: The paper excludes the first 0.5 s (100 frames at 200 fps) from its MSE.
BURN_IN_FRAMES = 100


def skew(w: np.ndarray) -> np.ndarray:
    """The paper's skew-symmetric Ω of an angular velocity ``w`` (rad/s), shape (3, 3)."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def paper_truth(n_frames: int = 1000, rate_hz: float = 200.0) -> np.ndarray:
    """True fiducial positions, shape (n_frames, 4, 3), mm; frame 0 is the start pose."""
    dt = 1.0 / rate_hz
    omega = skew(OMEGA_RAD_S)
    rotation = np.eye(3)
    truth = np.empty((n_frames, 4, 3))
    for k in range(n_frames):
        t_s = k * dt
        # t_k from rest under constant acceleration: ½ a t²
        translation = 0.5 * ACCEL_MM_S2 * t_s * t_s
        truth[k] = PAPER_FIDUCIALS_MM @ rotation.T + translation
        # R_k = R_{k-1} + dt · Ω · R_{k-1}
        rotation = rotation + dt * omega @ rotation
    return truth


def generate(
    seed: int = 0,
    n_frames: int = 1000,
    rate_hz: float = 200.0,
    noise_std_mm: tuple[float, float, float] = PAPER_NOISE_STD_MM,
) -> Scenario:
    """The paper's dataset with noise drawn from ``numpy.random.default_rng(seed)``."""
    truth = paper_truth(n_frames, rate_hz)
    rng = np.random.default_rng(seed)
    raw = measured(truth, rng, noise_std_mm)
    return Scenario(
        name="paper",
        rate_hz=rate_hz,
        fiducial_ids=np.arange(1, 5),
        geometry_mm=PAPER_GEOMETRY_MM,
        truth_mm=truth,
        raw_mm=raw,
        frame_sent=np.ones(n_frames, dtype=bool),
    )
