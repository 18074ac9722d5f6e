"""An end-to-end simulated day over real TCP: a barn process (3000x, the co-simulation
guard at 15 s) driven by the edge's curve controller through ModbusPlant, against the
in-process closed loop of the same controller on the same house.

The two runs differ by what the field link does, and nothing else (the barn in local mode is
the in-process loop bit for bit, tests/test_field_barn.py):

- rounding: the controller sees 0.1 °C / 0.1 % / 1 ppm / 0.1 ppm steps, and its commands
  go out in 0.1 % steps;
- polling: the edge acts on the barn clock of its latest sample, which ends past the 10-s
  grid by the barn's scan (about 3 s at 3000x: one loop wake-up of ~1 ms), and its commands
  take effect at the barn's next scan.

In-process, these two effects alone (12 runs: the curve on the default day, rounding through
the map's codec, the step times late by 0-2 s or 0-5 s and the commands by a further 0-2 s,
the first 300 s on the barn's own curve, six seeds; ``python tests/test_field_support.py``)
moved, on the current testbed: heat energy, fuel and cost by -0.55..-0.07 %, electricity
-2.55..-0.47 %, time in the TNZ at every zone +0.62..+5.09 %, NH3 hours +0.02..+0.66 %,
NH3 dose +0.52..+2.29 %, actuation changes -0.67..+0.13 %, CO2 hours within 0.01 %, weight
within 0.01 %, mortality not at all. Over Modbus the lateness can exceed that (after a
co-simulation hold the barn scans up to 10 s at once): on the testbed before its litter and
birds changes, two guarded days differed by up to 2x the in-process spread of that testbed
(NH3 hours +6.4 % against +3.0 %, electricity -4.0 % against -2.0 %). The tolerances are
about three times the in-process spread (NH3 hours: 1.5 times that +6.4 %; fixed floors
for the near-zero ones), so that a systematic error of the link (a scale, a word order, a
dropped command) fails and the link's own jitter does not.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from flocktwin.config import load_preset
from flocktwin.control import controller_context, load_controller
from flocktwin.field.modbus import ModbusPlant, ModbusPlantConfig
from flocktwin.study.closed_loop import run_closed_loop
from test_field_support import BarnProcess, edge_loop

pytestmark = [pytest.mark.slow, pytest.mark.heavy]

SPEED = 3000.0
#: KPI: (relative tolerance, absolute floor) -- see the module docstring for the reasons
TOLERANCE = {
    "energy_heat_kwh": (0.017, 0.0),
    "fuel_litres": (0.017, 0.0),
    "energy_cost_usd": (0.017, 0.0),
    "electricity_kwh": (0.08, 0.0),
    "nh3_hours_over_20ppm": (0.09, 0.0),
    "nh3_dose_ppm_h": (0.07, 0.0),
    "co2_hours_over_3000ppm": (0.002, 0.0),  # floor: 0.06 % seen, 0.2 % allowed
    "time_in_tnz_pct": (0.0, 0.5),  # points of a percentage (100 % in both runs)
    "time_in_tnz_all_zones_pct": (0.15, 0.0),
    "actuation_changes": (0.03, 0.0),
    "final_body_weight_g": (0.001, 0.0),  # floor: unchanged in-process
    "mortality_pct": (0.0, 0.001),  # points; unchanged in-process
}


def test_a_day_over_modbus_matches_the_in_process_run():
    cfg = load_preset("default", {"scenario": {"days": 1.0}})
    design = cfg.design_view()
    barn = BarnProcess(days=1.0, linger_s=3.0, speed=SPEED, hours=24.0, max_lead_s=15.0)
    try:
        plant = ModbusPlant(design, ModbusPlantConfig(port=barn.port, speed=SPEED, timeout_s=1.0))
        ctrl = load_controller("curve")
        ctrl.reset(controller_context(plant.spec, design))
        t_start = plant.t
        st = edge_loop(plant, ctrl, until_s=86400.0)
        plant.close()
        out = barn.result()
    finally:
        barn.kill()
    ref = run_closed_loop(cfg, load_controller("curve")).kpis
    got = out["kpis"]
    iv = np.array(st.intervals)
    lines = [
        f"edge: {st.steps} control steps from t={t_start:.0f} s, interval mean {iv.mean():.2f} s "
        f"(max {iv.max():.0f}), {st.rows} samples, {st.nan_rows} without data, {st.wall_s:.1f} s wall; "
        f"barn: {out['requests']} requests, {out['holds']} holds ({out['held_s']:.2f} s), "
        f"transitions {out['transitions']}",
        f"{'KPI':28s} {'in-process':>12s} {'Modbus':>12s} {'diff':>9s} {'tolerance':>10s}",
    ]
    bad = []
    for k, (rel, floor) in TOLERANCE.items():
        tol = max(rel * abs(ref[k]), floor)
        d = got[k] - ref[k]
        lines.append(f"{k:28s} {ref[k]:12.4f} {got[k]:12.4f} {d:+9.4f} {tol:10.4f}")
        if not abs(d) <= tol:
            bad.append(k)
    report = "\n".join(lines)
    print(report)
    assert st.nan_rows == 0 and plant.events()[0].kind == "barn_mode", report
    assert [t[2] for t in out["transitions"]] == ["remote"], f"the barn fell back: {report}"
    assert iv.mean() < 11.0, f"the edge could not keep up at {SPEED:g}x: {report}"
    assert out["t_s"] == 86400.0 and math.isclose(plant.t, 86400.0, abs_tol=5.0)
    assert not bad, f"KPIs outside tolerance {bad}:\n{report}"
