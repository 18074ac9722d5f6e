"""The MPC policy: from a twin state to the plant command, through one welfare-constrained
LTV QP (the estimator, the rule fallback and the plan bookkeeping live elsewhere).

``MpcPolicy`` builds the QP data of a step (disturbance forecast, nominal path,
re-linearised stages, the per-stage schedule of reference, welfare band, prices and
ventilation floor, the ventilation-mode bounds), solves it, and turns the first move into a
command. Its state between steps is a :class:`PolicyState` the caller owns, so the edge
controller and the cloud's day-ahead planner run the same policy with states of their own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from flocktwin import standards
from flocktwin._jit import njit
from flocktwin.config.control import ControlConfig
from flocktwin.control.base import ControllerContext
from flocktwin.control.ltv import NUQ, NXR, PHYS, Q_HT, Q_PAD, Q_SW, Q_TU, ltv_stages, nominal_path
from flocktwin.control.mpc import LtvMpc, MpcSolution, MpcWeights, StageData
from flocktwin.control.plan import Plan
from flocktwin.interface import WeatherService
from flocktwin.twin import layout as T
from flocktwin.twin.observe import forecast_disturbances

PAD_MIN_TUNNEL = 0.02  # pads need tunnel flow: below this tunnel share they only wet the litter [-]
TUNNEL_HEAT_LOCKOUT = 0.05  # tunnel share from which a stage past brooding gets no heat in tunnel mode [-]


@dataclass
class PolicyState:
    """What the policy carries from one step to the next.

    u_prev: the last applied QP input (fractions, NUQ); U_seq: the last solution's input
    sequence (N, NUQ) or None; w_last: the last measured disturbance row (twin layout NW);
    forecast_issued_s: a fixed forecast issue time (the planner's day-ahead forecast), or
    None to issue at each step. [s]"""

    u_prev: np.ndarray = field(default_factory=lambda: np.zeros(NUQ))
    U_seq: np.ndarray | None = None
    w_last: np.ndarray = field(default_factory=lambda: np.zeros(T.NW))
    forecast_issued_s: float | None = None
    # tightening of the NH3 / CO2 bounds over the whole horizon (the two-sensor gas rule:
    # the higher reading's excess over the estimate) [ppm]
    nh3_margin_ppm: float = 0.0
    co2_margin_ppm: float = 0.0


# the published chill rule's constants (standards.wind_chill), folded in by numba
_CHILL_K_PER_M_S = standards.CHILL_K_PER_M_S
_CHILL_MAX_K = standards.CHILL_MAX_K
_CHILL_REF_FACTOR = float(np.interp(standards.CHILL_REFERENCE_DAY, standards.CHILL_DAYS, standards.CHILL_FACTOR))


def _tables() -> np.ndarray:
    """The stored curves as one padded array for :func:`_schedule`: rows (x, y) of the Ross
    target, SKOV chill factor, Ross weight and Aviagen minimum ventilation tables."""
    pairs = [
        (standards.TARGET_DAYS, standards.TARGET_C),
        (standards.CHILL_DAYS, standards.CHILL_FACTOR),
        (standards.WEIGHT_DAYS, standards.WEIGHT_KG),
        (standards.MINVENT_KG, standards.MINVENT_M3_H),
    ]
    n = max(len(x) for x, _ in pairs)
    out = np.full((4, 3, n), np.nan)
    for i, (x, y) in enumerate(pairs):
        out[i, 0, : len(x)] = x
        out[i, 1, : len(y)] = y
        out[i, 2, 0] = len(x)
    return out


@njit(cache=True)
def _interp(tab, i, v):
    n = int(tab[i, 2, 0])
    return np.interp(v, tab[i, 0, :n], tab[i, 1, :n])


@njit(cache=True)
def _schedule(
    t_s,
    dt,
    N,
    u_tu,
    q_sw,
    q_tu,
    area,
    tab,
    fixed,
    band_lo,
    band_hi,
    backoff,
    peak_a,
    peak_b,
    el_peak,
    el_off,
    fuel,
    p_sw,
    p_tu,
    p_pump,
    heater_kw,
    birds,
    vent_frac,
    q_leak,
    flow_cap,
):
    """Per-stage schedule of one MPC step (compiled: a dozen small array operations per
    step add up over 12,096 steps a cycle): the wind chill of :func:`standards.wind_chill`
    linearised at the nominal tunnel flow (gain per unit tunnel fraction, 1 below the cap,
    the offset at the cap), the Ross target and the welfare band with its back-off, the
    energy price per input and the ventilation floor. Stage k ends at t_s + (k+1) dt;
    prices are taken at its middle."""
    offset = np.zeros(N)
    gain = np.empty(N)
    active = np.empty(N)
    target = np.empty(N)
    lo = np.empty(N)
    hi = np.empty(N)
    cost = np.zeros((N, NUQ))
    flow_min = np.empty(N)
    step_h = dt / 3600.0
    for k in range(N):
        age = (t_s + dt * (k + 1.0)) / 86400.0
        scale = _interp(tab, 1, age) / _CHILL_REF_FACTOR  # standards.chill_scale
        gain[k] = scale * _CHILL_K_PER_M_S * q_tu / area
        if _CHILL_K_PER_M_S * u_tu[k] * q_tu / area < _CHILL_MAX_K:
            active[k] = 1.0
        else:  # capped at the nominal flow: chill = scale x cap, flat in the tunnel fraction
            active[k] = 0.0
            offset[k] = -scale * _CHILL_MAX_K
        target[k] = _interp(tab, 0, age)
        if fixed:
            lo[k], hi[k] = band_lo + backoff, band_hi - backoff
        else:
            lo[k], hi[k] = target[k] + band_lo + backoff, target[k] + band_hi - backoff
        hour = ((t_s + dt * (k + 0.5)) / 3600.0) % 24.0
        peak = (hour >= peak_a and hour < peak_b) if peak_a <= peak_b else (hour >= peak_a or hour < peak_b)
        el = el_peak if peak else el_off
        cost[k, Q_SW] = el * p_sw * step_h
        cost[k, Q_TU] = el * p_tu * step_h
        cost[k, Q_HT] = fuel * heater_kw * step_h
        cost[k, Q_PAD] = el * p_pump * step_h
        q_min = _interp(tab, 3, _interp(tab, 2, age)) * birds / 3600.0
        flow_min[k] = min(max(vent_frac * q_min - q_leak, 0.0), flow_cap)
    return offset, gain, active, target, lo, hi, cost, flow_min


class MpcPolicy:
    """The welfare-constrained LTV MPC on the twin's parameters ``p`` for a house of
    ``context`` (its blueprint, contract and weather service)."""

    def __init__(self, context: ControllerContext, config: ControlConfig, p: np.ndarray, p_pa: float) -> None:
        self.config = config
        self.welfare = context.welfare
        self.weather: WeatherService | None = context.weather
        self.p = p
        self.p_pa = p_pa
        m = config.mpc
        self.N = m.horizon
        self.dt = m.dt_s
        self.mpc = LtvMpc(
            self.N,
            MpcWeights(m.q_temp, m.r_input, m.r_rate, m.slack_linear, m.slack_quadratic),
            max_iter=m.max_iter,
            eps=m.eps,
            strategy=m.welfare_strategy,
        )
        eq = context.equipment
        self.heater_kw = eq.heaters.capacity_kw
        # the tariff prices heat from an unvented heater; a vented one burns more per kWh delivered
        self.heater_eff = eq.heaters.efficiency
        lim = {s.name: (s.min, s.max) for s in context.spec.inputs}
        # QP bounds: equipment limits intersected with the contract's ranges
        self.u_lo = np.zeros(NUQ)
        self.u_hi = np.array(
            [
                min(1.0, lim["fan_sidewall"][1] / 100.0),
                min(1.0, lim["fan_tunnel"][1] / 100.0),
                min(1.0, lim["heater"][1] / self.heater_kw),
                min(1.0, lim["pad"][1] / 100.0),
            ]
        )
        self.limits = lim
        self.power_kw = np.array(
            [eq.sidewall_fans.count * eq.sidewall_fans.power_kw, eq.tunnel_fans.count * eq.tunnel_fans.power_kw]
        )
        self.pump_kw = eq.pads.pump_kw
        self.area = context.geometry.tunnel_cross_section_m2
        # tunnel flow at full command: the blueprint fan rating (used for air speed)
        self.tunnel_flow_m3_s = float(self.p[T.P_VENT_EFF] * self.p[T.P_QTU])
        self.birds = context.flock.birds_placed
        self._static: dict[str, np.ndarray] | None = None  # per-step constants, built on first use

    def _constants(self) -> dict[str, np.ndarray]:
        """Stage arrays that do not change between steps (read-only, shared by every StageData)."""
        if self._static is None:
            N, m, wf = self.N, self.config.mpc, self.welfare
            ev = self.p[T.P_VENT_EFF]
            q = np.array([ev * self.p[T.P_QSW], ev * self.p[T.P_QTU]])
            nh3_limit = wf.nh3_max_ppm if m.nh3_limit_ppm is None else m.nh3_limit_ppm
            c = {
                "u_lo": np.tile(self.u_lo, (N, 1)),
                "nh3_max": np.full(N, nh3_limit - m.backoff_nh3_ppm),
                "co2_max": np.full(N, wf.co2_max_ppm - m.backoff_co2_ppm),
                "rh_max": np.full(N, wf.rh_max_pct - m.backoff_rh_pct),
                "rate": np.asarray(m.max_rate_per_step, dtype=float),
                "flow_coef": q,
                "vent_share": q / q.sum(),
                "steps": np.arange(N) + 1.0,
                "tables": _tables(),
            }
            for a in c.values():
                a.setflags(write=False)
            self._static = c
        return self._static

    def disturbances(self, t_s: float, times: np.ndarray, state: PolicyState) -> np.ndarray:
        """Disturbance rows at ``times`` [s]: the weather service's forecast (issued now, or at
        ``state.forecast_issued_s``) over the last measured row. (len(times), NW)"""
        fc = None
        if self.weather is not None:
            issued = t_s if state.forecast_issued_s is None else state.forecast_issued_s
            fc = self.weather.forecast(issued, times)
        return forecast_disturbances(state.w_last, fc, times, self.p_pa)

    def reference(self, t_s: float, plan: Plan | None = None) -> tuple[float, bool]:
        """Felt-temperature reference at t_s and whether ``plan`` supplied it. [°C]"""
        if plan is not None and plan.covers(t_s):
            return plan.reference_at(t_s), True
        return standards.target_temperature(t_s / 86400.0), False

    def stage_data(
        self, t_s: float, x0: np.ndarray, state: PolicyState, plan: Plan | None = None, shift: bool = True
    ) -> tuple[StageData, np.ndarray, bool]:
        """The QP data for a step at t_s from the twin state x0 (full vector), linearised
        along the previous solution ``state.U_seq`` shifted by one step (``shift``) or as it
        stands (SQP-style re-linearisation); the reference follows ``plan`` where it covers
        the horizon. Returns (stage data, nominal path, whether the plan was used)."""
        N, dt, m = self.N, self.dt, self.config.mpc
        t_mid = t_s + dt * (np.arange(N) + 0.5)
        t_end = t_s + dt * (np.arange(N) + 1.0)
        W = self.disturbances(t_s, t_mid, state)
        Ubar = np.empty((N, NUQ))
        if state.U_seq is None:
            Ubar[:] = state.u_prev
        elif shift:
            Ubar[:-1] = state.U_seq[1:]
            Ubar[-1] = state.U_seq[-1]
        else:
            Ubar[:] = state.U_seq
        Ubar = np.clip(Ubar, self.u_lo, self.u_hi)
        Xn = nominal_path(x0, Ubar, W, self.p, dt, m.substeps, self.heater_kw)
        Ad = np.zeros((N, NXR, NXR))
        Bd = np.zeros((N, NXR, NUQ))
        cd = np.zeros((N, NXR))
        Hrh = np.zeros((N, NXR))
        rh0 = np.zeros(N)
        ltv_stages(Xn, Ubar, W, self.p, dt, self.heater_kw, Ad, Bd, cd, Hrh, rh0)
        # fan flow from the equipment data (air speed and the ventilation floor are about what
        # the fans move; the EKF's theta_vent is about how well that air mixes with the house)
        const = self._constants()
        q_sw, q_tu = float(const["flow_coef"][0]), float(const["flow_coef"][1])
        wf = self.welfare
        tariff = self.config.tariff
        a, b = tariff.peak_hours
        fixed = wf.tnz_mode == "fixed"
        sch = _schedule(
            t_s,
            dt,
            N,
            Ubar[:, Q_TU].copy(),
            q_sw,
            q_tu,
            self.area,
            const["tables"],
            fixed,
            float(wf.fixed_band_c[0]) if fixed else float(-wf.tnz_below_k),
            float(wf.fixed_band_c[1]) if fixed else float(wf.tnz_above_k),
            m.backoff_temp_k,
            float(a),
            float(b),
            tariff.electricity_peak_per_kwh,
            tariff.electricity_per_kwh,
            tariff.fuel_per_kwh_heat / self.heater_eff,
            self.power_kw[0],
            self.power_kw[1],
            self.pump_kw,
            self.heater_kw,
            float(self.birds),
            m.min_vent_fraction,
            float(self.p[T.P_QLEAK]),
            0.9 * (q_sw * self.u_hi[Q_SW] + q_tu * self.u_hi[Q_TU]),
        )
        offset, gain, active, target, lo, hi, cost, flow_min = sch
        plan_used = plan is not None and plan.covers(float(t_end[0]))
        if plan_used:
            assert plan is not None
            covered = np.array([plan.covers(float(tk)) for tk in t_end])
            ref = np.where(covered, [plan.reference_at(float(tk)) for tk in t_end], target)
        else:
            ref = target
        refs = np.minimum(np.maximum(ref, lo), hi)
        u_hi = np.empty((N, NUQ))
        u_hi[:] = self.u_hi
        tgt = standards.target_temperature(t_s / 86400.0)
        hot = x0[T.X_TA] > standards.welfare_band(self.welfare, t_s / 86400.0)[1]
        if not hot and float(W[:, T.W_TOUT].sum()) / N < tgt - m.tunnel_outdoor_margin_k:
            # minimum-ventilation mode: ramp the tunnel down within the rate limit, pads off;
            # transitional ventilation: once the side-wall fans are saturated, a few tunnel
            # fans may run (NH3 and moisture removal in cold weather late in the flock)
            cap = m.transitional_tunnel_max if state.u_prev[Q_SW] >= 0.95 * self.u_hi[Q_SW] else 0.0
            ramp = state.u_prev[Q_TU] - m.max_rate_per_step[Q_TU] * const["steps"]
            u_hi[:, Q_TU] = np.maximum(ramp, cap)
            u_hi[:, Q_PAD] = np.maximum(state.u_prev[Q_PAD] - m.max_rate_per_step[Q_PAD] * const["steps"], 0.0)
        elif t_s / 86400.0 >= m.tunnel_heat_lockout_day:
            # tunnel mode past brooding: no heat where the linearisation runs tunnel fans (ramped
            # down within the heater's rate limit so the QP stays feasible)
            tun = Ubar[:, Q_TU] >= TUNNEL_HEAT_LOCKOUT
            ramp = np.maximum(state.u_prev[Q_HT] - m.max_rate_per_step[Q_HT] * const["steps"], 0.0)
            u_hi[tun, Q_HT] = np.minimum(u_hi[tun, Q_HT], ramp[tun])
        d = StageData(
            Ad=Ad,
            Bd=Bd,
            cd=cd,
            Hrh=Hrh,
            rh0=rh0,
            chill_gain=gain,
            chill_active=active,
            chill_offset=offset,
            ref=refs,
            t_lo=lo,
            t_hi=hi,
            nh3_max=const["nh3_max"] - state.nh3_margin_ppm if state.nh3_margin_ppm > 0 else const["nh3_max"],
            co2_max=const["co2_max"] - state.co2_margin_ppm if state.co2_margin_ppm > 0 else const["co2_max"],
            rh_max=const["rh_max"],
            u_lo=const["u_lo"],
            u_hi=u_hi,
            rate=const["rate"],
            energy_cost=cost,
            flow_coef=const["flow_coef"],
            flow_min=flow_min,
            vent_share=const["vent_share"],
            heat_vent_max=m.heat_vent_sum_max,
        )
        return d, Xn, plan_used

    def solve(self, d: StageData, x0: np.ndarray, state: PolicyState) -> MpcSolution:
        """The QP of ``d`` from the twin state x0 (full vector)."""
        return self.mpc.solve(d, x0[PHYS], state.u_prev)

    def first_move(self, sol: MpcSolution, state: PolicyState) -> np.ndarray:
        """The solution's first input within the bounds, pads off without tunnel flow; the
        state takes the move and the clipped sequence for the next linearisation."""
        u = np.clip(sol.u[0], self.u_lo, self.u_hi)
        state.U_seq = np.clip(sol.u, self.u_lo, self.u_hi)
        return self.hold(u, state)

    def hold(self, u: np.ndarray, state: PolicyState) -> np.ndarray:
        """Apply the pad rule to ``u`` and make it ``state.u_prev``."""
        if u[Q_TU] < PAD_MIN_TUNNEL:
            u[Q_PAD] = 0.0  # pads without tunnel flow only wet the litter
        state.u_prev = u
        return u

    def predict(self, x: np.ndarray, u: np.ndarray, t_s: float, state: PolicyState) -> np.ndarray:
        """The twin state one step on from x under u held (nonlinear, RK4). (NX,)"""
        W = self.disturbances(t_s, np.array([t_s + 0.5 * self.dt]), state)
        return nominal_path(x, u[None], W, self.p, self.dt, self.config.mpc.substeps, self.heater_kw)[-1]

    def felt(self, x: np.ndarray, u: np.ndarray, age_d: float) -> float:
        """The twin's felt temperature under the published chill rule. [°C]"""
        return float(x[T.X_TA] - standards.wind_chill(age_d, u[Q_TU] * self.tunnel_flow_m3_s / self.area))

    def command(self, t_s: float, u: np.ndarray, clamp_events: list[str] | None = None) -> dict[str, float]:
        """Plant command from QP fractions, clamped to the contract's limits; a clamp that
        bites is appended to ``clamp_events``."""
        inlet = 0.0 if u[Q_SW] < 1e-3 else min(100.0, 5.0 + 120.0 * u[Q_SW])
        cmd = {
            "fan_sidewall": 100.0 * float(u[Q_SW]),
            "fan_tunnel": 100.0 * float(u[Q_TU]),
            "inlet": inlet,
            "heater": float(u[Q_HT]) * self.heater_kw,
            "pad": 100.0 * float(u[Q_PAD]),
        }
        out = {}
        for k, v in cmd.items():
            lo, hi = self.limits[k]
            c = min(max(v, lo), hi) if math.isfinite(v) else lo
            if abs(c - v) > 1e-6 * max(1.0, abs(hi)):
                if clamp_events is not None:
                    clamp_events.append(f"t={t_s:.0f} s {k}: {v!r} -> {c}")
            out[k] = c
        return out
