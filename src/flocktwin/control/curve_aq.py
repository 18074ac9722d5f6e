"""The curve controller with the air-quality override commercial controllers offer.

Rotem-, Munters- and Chore-Time-class controllers can raise minimum ventilation on a CO2
or NH3 reading. Here the minimum-ventilation duty is the larger of the Aviagen rate (the
curve controller's) and an air-quality duty that rises linearly from zero at a threshold
to the full side-wall capacity 500 ppm CO2 or 5 ppm NH3 above it, on the mean of the
healthy gas sensors. The extra air may be heated: the curve controller's rule against
heating while ventilating beyond the minimum counts the air-quality air as minimum.

The thresholds are the only setting; docs/mpc.md gives the grid they were chosen on.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from flocktwin.control.base import ControllerContext
from flocktwin.control.curve import CurveController

CO2_SPAN_PPM = 500.0  # full side-wall capacity this far above the threshold [ppm]
NH3_SPAN_PPM = 5.0  # [ppm]
# Frozen from `flocktwin tune` (winter, seeds 1-3, docs/mpc.md): no grid point reaches the
# MPC's welfare, so this is the one nearest it (fewest NH3 hours, then the best TNZ).
CO2_THRESHOLD_PPM = 2750.0
NH3_THRESHOLD_PPM = 14.0


class CurveAQController(CurveController):
    """:class:`CurveController` with the CO2/NH3 minimum-ventilation override."""

    def __init__(
        self, co2_threshold_ppm: float = CO2_THRESHOLD_PPM, nh3_threshold_ppm: float = NH3_THRESHOLD_PPM, **kw: float
    ) -> None:
        super().__init__(**kw)
        if not (0 < co2_threshold_ppm and 0 < nh3_threshold_ppm):
            raise ValueError("curve_aq: the CO2 and NH3 thresholds must be positive [ppm]")
        self.co2_threshold_ppm = co2_threshold_ppm
        self.nh3_threshold_ppm = nh3_threshold_ppm

    def reset(self, context: ControllerContext) -> None:
        super().reset(context)
        names = [s.name for s in context.spec.measurements]
        self.co2s = [n for n in names if n.startswith("co2_")]
        self.nh3s = [n for n in names if n.startswith("nh3_")]

    def air_quality_share(self, y: Mapping[str, float]) -> float:
        """Share of the full side-wall capacity the gas readings ask for (0 without a reading). [-]"""
        co2 = self._mean(y, self.co2s)
        nh3 = self._mean(y, self.nh3s)
        a = (co2 - self.co2_threshold_ppm) / CO2_SPAN_PPM if not math.isnan(co2) else 0.0
        b = (nh3 - self.nh3_threshold_ppm) / NH3_SPAN_PPM if not math.isnan(nh3) else 0.0
        return min(max(a, b, 0.0), 1.0)

    def minimum_ventilation_duty(self, age_d: float, y: Mapping[str, float]) -> float:
        return max(super().minimum_ventilation_duty(age_d, y), self.air_quality_share(y) * self.n_sw)
