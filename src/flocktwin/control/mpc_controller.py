"""The edge MPC controller: 1-Hz EKF on the twin, welfare-constrained LTV MPC every 5 min.

Composed of three parts: the estimator (:class:`~flocktwin.control.estimator.TwinEstimator`,
the EKF on the blueprint twin), the policy (:class:`~flocktwin.control.policy.MpcPolicy`, one
QP per step) and the rule fallback (:func:`~flocktwin.control.fallback.rule_inputs`, after
repeated unsolved QPs). The controller adds what the edge needs around them: the cloud plan
(checked, then the policy's reference while valid), the solve records and the summary.

Per step the policy (1) takes the EKF estimate (physical state plus the augmented
multipliers and NH3 emission), (2) builds the disturbance forecast from the weather service
(or holds the measured outdoor air when none is connected), (3) predicts the nominal path
under the previous solution shifted by one step and re-linearises every stage along it,
(4) solves the QP, (5) applies the first move after a last clamp to the equipment limits.
Without a valid plan the reference is the stored Ross curve by flock age.

The side-wall inlets are not a QP variable: they follow the side-wall fans (static pressure
control, as commercial controllers do), and close in tunnel mode.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from flocktwin.config.control import ControlConfig
from flocktwin.control.base import Controller, ControllerContext, ControllerError
from flocktwin.control.estimator import TwinEstimator
from flocktwin.control.fallback import rule_inputs
from flocktwin.control.gas_guard import GuardEvent, TwoSensorGuard, guards_for
from flocktwin.control.mpc import MpcSolution, StageData
from flocktwin.control.plan import Plan
from flocktwin.control.policy import MpcPolicy, PolicyState
from flocktwin.interface import Measurements
from flocktwin.twin import layout as T

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SolveRecord:
    """One MPC solve: what a user audits afterwards."""

    t_s: float
    status: str
    softened: bool
    iterations: int
    solve_ms: float
    slack_t_low_k: float
    slack_t_high_k: float
    slack_nh3_ppm: float
    slack_co2_ppm: float
    slack_rh_pct: float
    reference_c: float
    plan_used: bool
    fallback: bool = False  # the command came from the rule fallback (QP unsolved repeatedly)


class MPCController(Controller):
    """Welfare-constrained LTV MPC on the twin with a 1-Hz EKF (see module docstring)."""

    def __init__(self, config: ControlConfig | None = None) -> None:
        self.config = config or ControlConfig()
        self.control_interval_s = self.config.mpc.dt_s
        self.records: list[SolveRecord] = []
        self.clamp_events: list[str] = []
        self.plan: Plan | None = None
        self.plan_rejections: list[str] = []
        self.plans_received: list[Plan] = []

    # -- setup
    def reset(self, context: ControllerContext) -> None:
        if context.design is None:
            raise ControllerError("the MPC needs the house blueprint (ControllerContext.design)")
        self.ctx = context
        self.estimator = TwinEstimator(context)
        self.policy = MpcPolicy(context, self.config, self.estimator.p, self.estimator.p_pa)
        self.state = PolicyState()
        self.records = []
        self.clamp_events = []
        self.plan = None
        self.plans_received = []
        self.plan_rejections = []
        self.last_solution: MpcSolution | None = None
        self._unsolved = 0  # consecutive unsolved QPs
        se = context.design.sensors
        self.gas_guards: list[TwoSensorGuard] = (
            guards_for(self.estimator.names, {"nh3_": (se.nh3.accuracy, T.X_NH3), "co2_": (se.co2.accuracy, T.X_CO2)})
            if self.config.mpc.two_sensor_gas_rule
            else []
        )

    # -- the parts, for the edge (soft sync, live predictions) and for tests
    @property
    def ekf(self):
        return self.estimator.ekf

    @property
    def obs(self):
        return self.estimator.obs

    @property
    def p(self) -> np.ndarray:
        return self.estimator.p

    @property
    def u_prev(self) -> np.ndarray:
        return self.state.u_prev

    @property
    def N(self) -> int:  # noqa: N802  (the horizon's usual symbol)
        return self.policy.N

    @property
    def mpc(self):
        return self.policy.mpc

    # -- estimation at the sensor rate
    def observe(self, block: Measurements) -> None:
        self.estimator.observe(block)
        self.state.w_last = self.estimator.w_last
        for g in self.gas_guards:
            cols = [block.names.index(c) for c in g.channels if c in block.names]
            if len(cols) == 2 and block.values.shape[0]:
                g.observe(block.t, block.values[:, cols])

    @property
    def maintenance_events(self) -> list[GuardEvent]:
        """The gas guards' events, in time order (for the edge's outbox and for audits)."""
        return sorted((e for g in self.gas_guards for e in g.events), key=lambda e: e.t_s)

    def receive_plan(self, plan: Plan) -> bool:
        """Accept a cloud plan if it is well formed; a bad plan is refused with a reason."""
        reason = plan.problem()
        if reason is not None:
            self.plan_rejections.append(reason)
            log.warning("plan refused: %s", reason)
            return False
        self.plan = plan
        self.plans_received.append(plan)
        return True

    def twin_snapshot(self) -> np.ndarray:
        """The edge twin's state estimate (what soft sync sends to the cloud)."""
        return self.estimator.state

    def stage_data(self, t_s: float, x0: np.ndarray, shift: bool = True) -> tuple[StageData, np.ndarray, bool]:
        """The policy's QP data for a step at t_s from x0 with this controller's state and plan."""
        return self.policy.stage_data(t_s, x0, self.state, self.plan, shift)

    # -- the control step
    def step(self, t_s: float, y: Mapping[str, float]) -> dict[str, float]:
        if not self.estimator.ready:  # no observe() hook from this runner: estimate from this sample
            names = self.estimator.names
            vals = np.array([[y[n] for n in names]])
            self.observe(Measurements(names=tuple(names), t=np.array([t_s]), values=vals))
        x0 = self.estimator.state
        margins = {g.state_index: g.margin(x0) for g in self.gas_guards}  # the higher of two sensors binds
        self.state.nh3_margin_ppm = margins.get(T.X_NH3, 0.0)
        self.state.co2_margin_ppm = margins.get(T.X_CO2, 0.0)
        d, _Xn, plan_used = self.stage_data(t_s, x0)
        sol = self.policy.solve(d, x0, self.state)
        self.last_solution = sol
        for note in sol.notes:
            log.warning("t=%.0f s: %s", t_s, note)
        self._unsolved = 0 if "solved" in sol.status else self._unsolved + 1
        fallback = self._unsolved >= self.config.mpc.fallback_after_failures
        sm = sol.slack.max(axis=0)
        self.records.append(
            SolveRecord(
                t_s=t_s,
                status=sol.status,
                softened=sol.softened,
                iterations=sol.iterations,
                solve_ms=sol.solve_ms,
                slack_t_low_k=float(sm[0]),
                slack_t_high_k=float(sm[1]),
                slack_nh3_ppm=float(sm[2]),
                slack_co2_ppm=float(sm[3]),
                slack_rh_pct=float(sm[4]),
                reference_c=float(d.ref[0]),
                plan_used=plan_used,
                fallback=fallback,
            )
        )
        if fallback:
            u = rule_inputs(t_s, x0, d, self.state.u_prev, float(self.policy.birds))
            self.state.U_seq = None  # the next QP is linearised around the held rule input
            u = self.policy.hold(u, self.state)
        else:
            u = self.policy.first_move(sol, self.state)
        return self.policy.command(t_s, u, self.clamp_events)

    # -- summaries
    def slack_summary(self) -> dict[str, float]:
        """How often and how much the welfare bounds had to be softened."""
        n = len(self.records)
        soft = [r for r in self.records if r.softened]
        used = [
            r
            for r in soft
            if max(r.slack_t_low_k, r.slack_t_high_k, r.slack_nh3_ppm, r.slack_rh_pct) > 1e-3 or r.slack_co2_ppm > 0.1
        ]
        return {
            "solves": float(n),
            "softened_solves": float(len(soft)),
            "slack_used_solves": float(len(used)),
            "max_slack_t_low_k": max((r.slack_t_low_k for r in soft), default=0.0),
            "max_slack_t_high_k": max((r.slack_t_high_k for r in soft), default=0.0),
            "max_slack_nh3_ppm": max((r.slack_nh3_ppm for r in soft), default=0.0),
            "max_slack_co2_ppm": max((r.slack_co2_ppm for r in soft), default=0.0),
            "max_slack_rh_pct": max((r.slack_rh_pct for r in soft), default=0.0),
            "solve_ms_median": float(np.median([r.solve_ms for r in self.records])) if n else 0.0,
            "solve_ms_p99": float(np.percentile([r.solve_ms for r in self.records], 99)) if n else 0.0,
            "unsolved": float(sum(1 for r in self.records if "solved" not in r.status)),
            "fallback_steps": float(sum(1 for r in self.records if r.fallback)),
            "plans_received": float(len(self.plans_received)),
            "plan_solve_s_max": max((p.solve_s for p in self.plans_received), default=0.0),
            "plan_cost_usd_mean": float(np.mean([p.cost for p in self.plans_received])) if self.plans_received else 0.0,
        }
