"""The cloud's day-ahead planner (slow loop).

Once a day it optimises the next ``horizon_h`` hours at ``dt_s`` steps on the cloud twin
(started from the edge twin's synchronised state), with the day-ahead weather forecast,
the expected growth (bird mass and age advance along the horizon), and the tariff
(time-of-use electricity, fuel). Its felt-temperature trajectory is the next day's
reference for the edge MPC: cost-optimal inside the thermoneutral band. It is the same
LTV QP as the edge MPC on a coarser grid with a weaker comfort weight, so it solves in
milliseconds to a few tenths of a second.
"""

from __future__ import annotations

import time

import numpy as np

from flocktwin import standards
from flocktwin.config.control import ControlConfig
from flocktwin.control.base import ControllerContext
from flocktwin.control.ltv import PHYS, Q_TU, R_TA
from flocktwin.control.mpc_controller import MPCController
from flocktwin.control.plan import Plan


class DayAheadPlanner:
    """Plans felt-temperature references with the MPC machinery on an hourly grid."""

    def __init__(self, context: ControllerContext, config: ControlConfig | None = None) -> None:
        cfg = config or ControlConfig()
        pl = cfg.planner
        self.band_k = pl.reference_band_k
        q_temp = pl.q_temp
        mpc = cfg.mpc.model_copy(
            update={
                "dt_s": pl.dt_s,
                "horizon": round(pl.horizon_h * 3600.0 / pl.dt_s),
                "q_temp": q_temp,
                "max_rate_per_step": (1.0, 1.0, 1.0, 1.0),
                "substeps": max(cfg.mpc.substeps, int(pl.dt_s / 30.0)),
            }
        )
        self._ctl = MPCController(cfg.model_copy(update={"mpc": mpc}))
        self._ctl.reset(context)

    def plan(self, t_s: float, x_twin: np.ndarray, u_now: np.ndarray | None = None) -> Plan:
        """A plan from t_s for the twin state ``x_twin`` (full twin vector)."""
        t0 = time.perf_counter()
        c = self._ctl
        if u_now is not None:
            c.u_prev = np.asarray(u_now, dtype=float)
        c.U_seq = None
        d, _Xn, _ = c.stage_data(t_s, np.asarray(x_twin, dtype=float))
        sol = c.mpc.solve(d, np.asarray(x_twin, dtype=float)[PHYS], c.u_prev)
        felt = sol.x[:, R_TA] - d.chill_gain * d.chill_active * sol.u[:, Q_TU] + d.chill_offset * d.chill_active
        felt = np.clip(felt, d.t_lo, d.t_hi)
        ages = (t_s + c.dt * (np.arange(c.N) + 1.0)) / 86400.0
        target = np.interp(ages, standards.TARGET_DAYS, standards.TARGET_C)
        felt = np.clip(felt, target - self.band_k, target + self.band_k)
        cost = float(np.sum(d.energy_cost * sol.u))
        return Plan(
            issued_s=t_s,
            t0_s=t_s,
            dt_s=c.dt,
            reference_c=felt,
            cost=cost,
            solve_s=time.perf_counter() - t0,
        )
