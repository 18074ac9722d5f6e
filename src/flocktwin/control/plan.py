"""A setpoint plan from the cloud's day-ahead planner, as the edge receives it."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Plan:
    """Felt-temperature reference trajectory, one value per step from ``t0_s``.

    issued_s, t0_s: seconds after placement. [s]; dt_s: step. [s]
    reference_c: planned felt temperature at the end of each step. [°C]
    cost: planned energy cost over the horizon. [$]
    """

    issued_s: float
    t0_s: float
    dt_s: float
    reference_c: np.ndarray
    cost: float = float("nan")
    solve_s: float = float("nan")

    def problem(self) -> str | None:
        """Why the edge must refuse this plan, or None if it is well formed."""
        r = np.asarray(self.reference_c, dtype=float)
        if r.ndim != 1 or r.size == 0:
            return "plan has no reference values"
        if not np.all(np.isfinite(r)):
            return "plan reference contains non-finite values"
        if r.min() < 5.0 or r.max() > 40.0:
            return f"plan reference {r.min():.1f}..{r.max():.1f} °C lies outside 5..40 °C"
        if not (np.isfinite(self.dt_s) and self.dt_s > 0 and np.isfinite(self.t0_s)):
            return "plan timing is invalid"
        return None

    def covers(self, t_s: float) -> bool:
        return self.t0_s <= t_s <= self.t0_s + self.dt_s * len(self.reference_c)

    def reference_at(self, t_s: float) -> float:
        """Linear interpolation between step ends (the first value holds before it). [°C]"""
        ts = self.t0_s + self.dt_s * (np.arange(len(self.reference_c)) + 1.0)
        return float(np.interp(t_s, ts, self.reference_c))
