"""The reference design's rule-based controller (Neethirajan, Sec. VI.D).

Static lookup tables on the mean house temperature, as the paper describes them:
"If Temp > 25 °C, turn on Fan 2; if Temp > 27 °C, turn on Fan 3 and open inlet dampers
50 %; if Temp < 20 °C, activate heater and close 50 % of inlets"; "if T_in > 27 °C
increase to 100 %". The paper gives no hysteresis and no age dependence, and we add
none: this baseline is kept as published. Where the paper is silent we fill in the
least we must to run a real house: fan 1 always runs (minimum ventilation), and above
29 °C the house goes to full tunnel with pads above 30 °C (a house without tunnel fans
runs every side-wall fan with the inlets open instead).
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from flocktwin.control.base import Controller, ControllerContext


class ReferenceRBC(Controller):
    control_interval_s = 60.0

    def __init__(self) -> None:
        self._fan_pct = 100.0 / 6.0
        self._heater_kw = 0.0
        self._temps: list[str] = []
        self._tunnel = True

    def reset(self, context: ControllerContext) -> None:
        n = max(context.equipment.sidewall_fans.count, 1)
        self._fan_pct = 100.0 / n
        self._heater_kw = context.equipment.heaters.capacity_kw
        self._tunnel = context.equipment.tunnel_fans.count > 0
        self._temps = [s.name for s in context.spec.measurements if s.name.startswith("temp_")]

    def step(self, t_s: float, y: Mapping[str, float]) -> dict[str, float]:
        vals = [y[n] for n in self._temps if not math.isnan(y[n])]
        if not vals:  # all sensors lost: safe default, minimum ventilation and no heat
            return {
                "fan_sidewall": self._fan_pct,
                "fan_tunnel": 0.0,
                "inlet": 50.0,
                "heater": 0.0,
                "pad": 0.0,
            }
        temp = sum(vals) / len(vals)
        f1 = self._fan_pct
        if temp < 20.0:
            return {
                "fan_sidewall": f1,
                "fan_tunnel": 0.0,
                "inlet": 25.0,
                "heater": self._heater_kw,
                "pad": 0.0,
            }
        if temp <= 25.0:
            return {"fan_sidewall": f1, "fan_tunnel": 0.0, "inlet": 50.0, "heater": 0.0, "pad": 0.0}
        if temp <= 27.0:
            return {"fan_sidewall": 2 * f1, "fan_tunnel": 0.0, "inlet": 50.0, "heater": 0.0, "pad": 0.0}
        if temp <= 29.0:
            return {"fan_sidewall": 3 * f1, "fan_tunnel": 0.0, "inlet": 50.0, "heater": 0.0, "pad": 0.0}
        if not self._tunnel:
            return {"fan_sidewall": 100.0, "fan_tunnel": 0.0, "inlet": 100.0, "heater": 0.0, "pad": 0.0}
        return {
            "fan_sidewall": 0.0,
            "fan_tunnel": 100.0,
            "inlet": 0.0,
            "heater": 0.0,
            "pad": 100.0 if temp > 30.0 else 0.0,
        }
