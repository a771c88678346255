"""The paper's filter written plainly: one 9×9 Kalman filter per fiducial.

This is the reference the fast :class:`~kf_service.core.kalman.FilterBank` is tested
against, equation by equation as printed in the paper (state order
``[t_x, v_x, a_x, t_y, v_y, a_y, t_z, v_z, a_z]``). It is also the "straightforward
numpy" baseline of ``benchmarks/filter_speed.py``. Nothing here is tuned for speed
beyond building ``A`` and ``Q`` once per ``dt``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .equations import predict_covariance, update
from .noise import ProcessNoise, transition_block
from .settings import ModelSettings

FloatArray = NDArray[np.float64]

#: H picks the three positions out of the 9-state vector (the paper's H).
H = np.zeros((3, 9))
H[0, 0] = H[1, 3] = H[2, 6] = 1.0


def transition_9(dt_s: float) -> FloatArray:
    """The paper's 9×9 ``A``: three constant-acceleration blocks on the diagonal."""
    return np.kron(np.eye(3), transition_block(dt_s)).astype(np.float64)


def process_noise_9(noise: ProcessNoise, dt_s: float) -> FloatArray:
    """The 9×9 ``Q``: the per-axis block repeated on the diagonal."""
    return np.kron(np.eye(3), noise.q_block(dt_s)).astype(np.float64)


class TextbookFilter:
    """One fiducial, one 9×9 filter, the paper's equations line by line.

    Args:
        noise: process-noise model.
        r_mm2: measurement variance per axis, shape (3,), mm².
        p0_diag: initial covariance diagonal for ``[p, v, a]`` of each axis, shape (3,).
    """

    def __init__(
        self,
        noise: ProcessNoise,
        r_mm2: FloatArray | tuple[float, float, float],
        p0_diag: FloatArray | tuple[float, float, float] = ModelSettings.p0_diag,
    ) -> None:
        self.noise = noise
        self.R = np.diag(np.asarray(r_mm2, dtype=np.float64))
        self.P0 = np.kron(np.eye(3), np.diag(np.asarray(p0_diag, dtype=np.float64)))
        self.x: FloatArray | None = None
        self.P: FloatArray | None = None
        #: This frame's innovation ``y = z − H x⁻`` (3,), its covariance ``S`` (3, 3)
        #: and ``NIS = yᵀ S⁻¹ y``; NaN when the frame brought no update.
        self.y = np.full(3, np.nan)
        self.S = np.full((3, 3), np.nan)
        self.nis = float("nan")
        # A and Q depend on dt (and the noise model) only; rebuilding them every frame
        # would make this baseline slower than any straightforward implementation.
        self._cached_for: tuple[float, ProcessNoise] | None = None
        self._A = np.eye(9)
        self._Q = np.zeros((9, 9))

    def reset(self) -> None:
        """Forget the state; the filter restarts at its next measurement."""
        self.x = None
        self.P = None

    def step(self, z_mm: FloatArray, dt_s: float) -> None:
        """Predict over ``dt_s`` and update with ``z_mm`` (shape (3,)); NaN z = predict only."""
        seen = bool(np.isfinite(z_mm).all())
        self.y = np.full(3, np.nan)
        self.S = np.full((3, 3), np.nan)
        self.nis = float("nan")
        if self.x is None or self.P is None:
            if seen:
                # x_0 = [z_x, 0, 0, z_y, 0, 0, z_z, 0, 0],  P_0 as configured
                self.x = H.T @ z_mm
                self.P = self.P0.copy()
            return
        if self._cached_for != (dt_s, self.noise):
            self._cached_for = (dt_s, self.noise)
            self._A = transition_9(dt_s)
            self._Q = process_noise_9(self.noise, dt_s)
        A, Q = self._A, self._Q
        # x⁻_k = A x_{k-1}
        x_prior = A @ self.x
        # P⁻_k = A P_{k-1} Aᵀ + Q
        P_prior = predict_covariance(self.P, A, Q)
        if not seen:
            self.x, self.P = x_prior, P_prior
            return
        # S_k = H P⁻_k Hᵀ + R,  K_k = P⁻_k Hᵀ S_k⁻¹,  P_k = (I − K_k H) P⁻_k
        S, S_inv, K, self.P = update(P_prior, H, self.R)
        # y_k = z_k − H x⁻_k
        y = z_mm - H @ x_prior
        # x_k = x⁻_k + K_k (z_k − H x⁻_k)
        self.x = x_prior + K @ y
        self.y, self.S = y, S
        # NIS_k = y_kᵀ S_k⁻¹ y_k
        self.nis = float(y @ S_inv @ y)

    @property
    def position_mm(self) -> FloatArray:
        """``z_{k,r} = H x_k``, shape (3,); NaN before the first measurement."""
        return np.full(3, np.nan) if self.x is None else H @ self.x

    @property
    def std_mm(self) -> FloatArray:
        """sqrt of the position variances ``diag(H P Hᵀ)``, shape (3,); NaN before start."""
        return np.full(3, np.nan) if self.P is None else np.sqrt(np.diag(H @ self.P @ H.T))
