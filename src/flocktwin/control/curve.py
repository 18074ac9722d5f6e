"""A commercial-style curve controller, as US broiler farms run today.

What it does, as a Rotem/Chore-Time class controller would be set up (Aviagen 2018
Environmental Management; Czarick & Fairchild, UGA Poultry Housing Tips):

- setpoint curve by growth day (the Ross whole-house brooding table);
- minimum ventilation on a 5-min timer, the on-time sized by expected bird weight from
  Aviagen's minimum-ventilation rates (m³/h per bird);
- staged side-wall fans above setpoint with hysteresis, then tunnel ventilation with
  entry and exit on temperature;
- in tunnel mode the fan stage is chosen on the *felt* temperature, with a wind-chill
  estimate from the tunnel air speed and the bird age;
- two-stage heat (brooders, then forced-air) with hysteresis;
- pads in tunnel mode above a temperature, cut off at high RH.

It sees only the benchmark contract; bird weight is the expected weight for the age.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

from flocktwin import standards
from flocktwin.control.base import Controller, ControllerContext


class CurveController(Controller):
    control_interval_s = 10.0

    def __init__(self, timer_cycle_s: float = 300.0) -> None:
        self.timer_cycle_s = timer_cycle_s
        self.tunnel = False
        self.fan_stage = 0  # extra side-wall fans above minimum ventilation
        self.heat_stage = 0
        self.pad_on = False
        self.tunnel_stage = 0

    def reset(self, context: ControllerContext) -> None:
        eq = context.equipment
        self.n_sw = max(eq.sidewall_fans.count, 1)
        self.q_sw = 0.8 * eq.sidewall_fans.free_air_flow_m3_s  # at ~20 Pa
        self.n_tu = max(eq.tunnel_fans.count, 1)
        self.has_tunnel = eq.tunnel_fans.count > 0  # a cross-ventilated house stays on its side-wall fans
        self.q_tu = 0.8 * eq.tunnel_fans.free_air_flow_m3_s
        self.area = context.geometry.tunnel_cross_section_m2
        self.birds = context.flock.birds_placed
        h = eq.heaters
        self.heat1 = h.brooder_count * h.brooder_kw if h.brooder_count else 0.5 * h.capacity_kw
        self.heat2 = h.capacity_kw
        self.temps = [s.name for s in context.spec.measurements if s.name.startswith("temp_")]
        self.rhs = [s.name for s in context.spec.measurements if s.name.startswith("rh_") and s.name != "rh_out"]

    def minimum_ventilation_duty(self, age_d: float, y: Mapping[str, float]) -> float:
        """Side-wall fans' minimum-ventilation duty, in fans' worth of running time: the
        Aviagen rate for the expected bird weight (the timer runs the fractional part). [-]"""
        q_min = standards.minimum_ventilation(standards.expected_weight(age_d)) * self.birds / 3600.0
        return q_min / self.q_sw

    @staticmethod
    def _mean(y: Mapping[str, float], names: list[str]) -> float:
        vals = [y[n] for n in names if not math.isnan(y[n])]
        return sum(vals) / len(vals) if vals else math.nan

    def _chill(self, age: float, v: float) -> float:
        return float(standards.wind_chill(age, v))

    def step(self, t_s: float, y: Mapping[str, float]) -> dict[str, float]:
        age = t_s / 86400.0
        sp = standards.target_temperature(age)
        temp = self._mean(y, self.temps)
        rh = self._mean(y, self.rhs)
        if math.isnan(temp):  # no temperature at all: minimum ventilation, no heat
            temp = sp
        duty = self.minimum_ventilation_duty(age, y)
        n_cont = math.floor(duty)
        on = (t_s % self.timer_cycle_s) < (duty - n_cont) * self.timer_cycle_s
        n_min = n_cont + (1 if on else 0)
        # tunnel entry/exit on temperature
        if self.has_tunnel and not self.tunnel and temp > sp + 5.0 and self.fan_stage >= self.n_sw - 1:
            self.tunnel = True
            self.tunnel_stage = max(2, math.ceil(0.5 * self.n_tu))
        elif self.tunnel and temp < sp + 1.5:
            self.tunnel = False
            self.fan_stage = self.n_sw - 2
            self.pad_on = False
        if self.tunnel:
            v = self.tunnel_stage * self.q_tu / self.area
            felt = temp - self._chill(age, v)
            if felt > sp + 1.5 and self.tunnel_stage < self.n_tu:
                self.tunnel_stage += 1
            elif felt < sp - 0.5 and self.tunnel_stage > 2:
                self.tunnel_stage -= 1
            if not self.pad_on and temp > max(sp + 8.0, 29.0) and (math.isnan(rh) or rh < 75.0):
                self.pad_on = True
            elif self.pad_on and (temp < max(sp + 6.0, 27.0) or (not math.isnan(rh) and rh > 85.0)):
                self.pad_on = False
            return {
                "fan_sidewall": 0.0,
                "fan_tunnel": 100.0 * self.tunnel_stage / self.n_tu,
                "inlet": 0.0,
                "heater": 0.0,
                "pad": 100.0 if self.pad_on else 0.0,
            }
        # side-wall stages above setpoint, 1 K per stage, 0.5 K hysteresis
        want = math.floor(temp - sp - 1.0) + 1 if temp > sp + 1.0 else 0
        if want > self.fan_stage:
            self.fan_stage = min(want, self.n_sw)
        elif want < self.fan_stage - 0 and temp < sp + 1.0 + self.fan_stage - 1 - 0.5:
            self.fan_stage = max(want, 0)
        # heat: stage 1 below sp-0.5, stage 2 below sp-1.5, off above sp+0.3
        if temp < sp - 1.5:
            self.heat_stage = 2
        elif temp < sp - 0.5:
            self.heat_stage = max(self.heat_stage, 1)
        elif temp > sp + 0.3:
            self.heat_stage = 0
        elif temp > sp - 0.5 and self.heat_stage == 2:
            self.heat_stage = 1
        heater = (0.0, self.heat1, self.heat2)[self.heat_stage]
        n_on = min(self.n_sw, n_min + self.fan_stage)
        if heater > 0 and n_on > n_min:  # never heat and ventilate beyond minimum together
            n_on = n_min
        inlet = min(100.0, 100.0 * n_on / self.n_sw * 1.2) if n_on else 5.0
        return {
            "fan_sidewall": 100.0 * n_on / self.n_sw,
            "fan_tunnel": 0.0,
            "inlet": inlet,
            "heater": heater,
            "pad": 0.0,
        }
