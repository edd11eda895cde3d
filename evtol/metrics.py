"""The paper's Table 5 metric, defined once (used by the harness, the plant process and gcs_tools)."""

from __future__ import annotations

import numpy as np

RMSE_CHANNELS = ("vx_m_s", "vy_m_s", "vz_m_s", "pitch_rate_deg_s", "roll_rate_deg_s", "yaw_rate_deg_s")


def table5_rmse(x: np.ndarray) -> dict[str, float]:
    """RMSE with zero references of Table 3's x1..x6 over the rows of x (K, >= 6), as in Table 5.

    Speeds in m/s, rates in deg/s; ``sum`` is the plain sum of the six (the paper's "Sum").
    """
    x = np.asarray(x, dtype=float)
    cols = (x[:, 0], x[:, 1], x[:, 2], np.degrees(x[:, 3]), np.degrees(x[:, 4]), np.degrees(x[:, 5]))
    out = {name: float(np.sqrt(np.mean(c**2))) for name, c in zip(RMSE_CHANNELS, cols, strict=True)}
    out["sum"] = float(sum(out.values()))
    return out
