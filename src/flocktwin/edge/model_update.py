"""Residual model updates at the edge: a ``ParameterUpdate`` from the cloud becomes the
twin's residual only when it beats the active one on the edge's own recent data.

The cloud offers a registered version as the registry's ``.npz`` bytes with their SHA-256
(``ParameterUpdate.weights``, ``sha256``, ``version``). :class:`ModelUpdater`:

1. refuses an offer whose bytes do not hash to ``sha256``, that does not load as a
   network, or when the controller runs no twin (``RESIDUAL_REJECTED``);
2. keeps the offer pending (``RESIDUAL_DEFERRED``) until ``min_hours`` contiguous hours
   have been recorded *after it arrived* (data the cloud has not trained on), then
   compares it with the active model on those hours (:meth:`ActiveResidual.consider`:
   the training loss's data term over 1-h predictions from the twin's own hourly
   estimates, context unknown) and activates it only if it is more than ``margin`` better
   (``RESIDUAL_ACTIVATED``, else ``RESIDUAL_REJECTED``);
3. on activation hands the hybrid parameter vector to the controller's estimator, EKF and
   MPC (:func:`apply_params`), keeping the previous version for a rollback
   (``action='rollback'``, ``RESIDUAL_ROLLED_BACK``), which restores the previous vector
   bit for bit.

Every decision goes out as an outbox event (``emit``: the gateway's event writer), so the
cloud sees what each edge runs. numpy only: no training library at the edge.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import logging
import warnings
import zipfile
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from flocktwin.edge.protocol import ParameterUpdate
from flocktwin.interface import WeatherService
from flocktwin.twin import layout as T
from flocktwin.twin.registry import ActivationEvent, ActiveResidual, net_from_bytes
from flocktwin.twin.residual.network import ResidualNet

log = logging.getLogger(__name__)

PRIORITY = 3  # model decisions: operational, not welfare-critical
CODES = {"activated": "RESIDUAL_ACTIVATED", "rejected": "RESIDUAL_REJECTED", "rolled_back": "RESIDUAL_ROLLED_BACK"}


def minute_means(U: np.ndarray, W: np.ndarray, Y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """1-min means of 1-Hz rows, whole minutes only (an all-NaN minute stays NaN)."""
    m = U.shape[0] // 60
    n = m * 60

    def mean(a: np.ndarray) -> np.ndarray:
        return np.nanmean(a[:n].reshape(m, 60, a.shape[1]), axis=1) if m else np.zeros((0, a.shape[1]))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN minute stays NaN
        return mean(U), mean(W), mean(Y)


def group_means(Y: np.ndarray, groups: np.ndarray) -> np.ndarray:
    """Per-row means of the channels of each measurement group (NaN where none has data)."""
    out = np.full((Y.shape[0], T.NYG), np.nan)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for g in range(T.NYG):
            cols = groups == g
            if cols.any():
                out[:, g] = np.nanmean(Y[:, cols], axis=1)
    return out


@dataclass
class RecentHour:
    """One closed hour: the twin's estimate at its start (NX,) and the hour's 1-min means
    of inputs (60, NU), disturbances (60, NW) and measured group means (60, NYG)."""

    x0: np.ndarray
    U: np.ndarray
    W: np.ndarray
    Y: np.ndarray
    t_end: float  # plant time of the hour's last sample [s]


class RecentData:
    """The last ``max_hours`` contiguous hours (a gap starts the buffer again)."""

    def __init__(self, max_hours: int = 24) -> None:
        self.hours: deque[RecentHour] = deque(maxlen=max_hours)
        self.added = 0  # hours added since the start (a clock for "recorded after")

    def add(self, hour: RecentHour, t_first: float, sample_s: float = 1.0) -> None:
        if self.hours and abs(t_first - self.hours[-1].t_end - sample_s) > 0.5 * sample_s + 1e-6:
            log.info("recent data: a gap of %.0f s; the buffer starts again", t_first - self.hours[-1].t_end)
            self.hours.clear()
        self.hours.append(hour)
        self.added += 1

    def __len__(self) -> int:
        return len(self.hours)

    def fresh(self, since: int) -> int:
        """Contiguous hours held that were added after the ``added`` count ``since``."""
        return min(self.added - since, len(self.hours))

    def arrays(self, last: int | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(X_start, U, W, Y) per minute of the ``last`` hours (all: None) for
        :func:`flocktwin.twin.registry.recent_loss`: X_start holds each hour's start
        estimate on its 60 rows (only the hours' first rows are prediction origins, at
        ``stride`` 60)."""
        hs = list(self.hours)[-last:] if last else list(self.hours)
        X = np.concatenate([np.repeat(h.x0[None], h.U.shape[0], axis=0) for h in hs])
        return (
            X,
            np.concatenate([h.U for h in hs]),
            np.concatenate([h.W for h in hs]),
            np.concatenate([h.Y for h in hs]),
        )


def apply_params(controller: object, p: np.ndarray) -> None:
    """Make the controller's twin run ``p``: its estimator, its EKF and its MPC policy share
    the one vector (``control.estimator.TwinEstimator.p``). The EKF's Jacobian sparsity
    pattern is computed on its first run from ``p``; a residual adds entries, so the
    pattern is dropped and rebuilt on the next run."""
    est = getattr(controller, "estimator", None)
    if est is None or not hasattr(est, "p"):
        raise TypeError(f"{type(controller).__name__} runs no twin estimator")
    p = np.ascontiguousarray(p, dtype=float)
    est.p = p
    policy = getattr(controller, "policy", None)
    if policy is not None and hasattr(policy, "p"):
        policy.p = p
    ekf = getattr(est, "ekf", None)
    if ekf is not None:
        ekf.p = p
        ekf._flat = None  # rebuild the carried states' Jacobian pattern for this p


def _iso(t: float) -> str:
    return dt.datetime.fromtimestamp(t, dt.UTC).isoformat(timespec="seconds")


class ModelUpdater:
    """See the module docstring. ``controller``: the gateway's controller (reset before the
    first hour); ``names``: the plant's measurement columns; ``weather``: the irradiance
    nowcast (GHI 0 without one); ``emit(code, priority, detail)``: the outbox event writer;
    ``now()``: record time, seconds since the epoch."""

    def __init__(
        self,
        controller: object,
        names: Sequence[str],
        weather: WeatherService | None,
        emit: Callable[[str, int, dict], None],
        now: Callable[[], float],
        min_hours: int = 6,
        max_hours: int = 24,
        margin: float = 0.02,
    ) -> None:
        self.ctl, self.names, self.weather = controller, list(names), weather
        self.emit, self.now = emit, now
        self.min_hours, self.margin = min_hours, margin
        self.recent = RecentData(max_hours)
        self.residual = ActiveResidual()
        self.pending: tuple[ParameterUpdate, ResidualNet, int] | None = None  # offer, net, hours at arrival
        self._x_prev: np.ndarray | None = None
        self._p_phys: np.ndarray | None = None
        self._compared = 0  # hours the last comparison ran on

    # ------------------------------------------------------------------ the twin
    def _twin(self) -> bool:
        return getattr(self.ctl, "ekf", None) is not None and hasattr(self.ctl, "twin_snapshot")

    def physics(self) -> np.ndarray:
        """The physics part of the twin's parameters (p[:NP]), as at the first use."""
        if self._p_phys is None:
            self._p_phys = np.array(np.asarray(self.ctl.p)[: T.NP], dtype=float)  # type: ignore[attr-defined]
        return self._p_phys

    def on_hour(self, t: np.ndarray, values: np.ndarray) -> None:
        """The gateway closed an hour of 1-Hz samples ``values`` (all measurement columns)
        at plant times ``t`` [s]: keep it as recent data, then decide a pending offer."""
        if not self._twin():
            return
        obs = self.ctl.obs  # type: ignore[attr-defined]
        ghi = self.weather.irradiance(t) if self.weather is not None else np.zeros(t.size)
        U, W, Ych = obs.arrays(self.names, values, ghi)
        Um, Wm, Ym = minute_means(U, W, Ych)
        x_end = np.array(self.ctl.twin_snapshot(), dtype=float)  # type: ignore[attr-defined]
        if self._x_prev is not None and Um.shape[0] >= 60:
            hour = RecentHour(self._x_prev, Um[:60], Wm[:60], group_means(Ym[:60], obs.groups), float(t[-1]))
            sample = float(np.median(np.diff(t))) if t.size > 1 else 1.0
            self.recent.add(hour, float(t[0]), sample)
        elif self._x_prev is not None:
            self.recent.hours.clear()  # a short hour breaks the contiguity
        self._x_prev = x_end
        if self.pending is not None and self.recent.fresh(self.pending[2]) >= self.min_hours:
            msg, net, since = self.pending
            self.pending = None
            self._decide(msg, net, self.recent.fresh(since))

    # ------------------------------------------------------------------ messages
    def on_update(self, msg: ParameterUpdate) -> None:
        """A ``ParameterUpdate`` from the cloud (see the module docstring)."""
        if msg.action == "rollback":
            self.rollback(f"cloud request {msg.update_id}")
            return
        if msg.version is None:
            # named physics parameters only: not a model; per-barn parameters are not applied here
            self.emit("PARAMETER_UPDATE_NOT_APPLIED", PRIORITY, {"update_id": msg.update_id, "reason": "no model"})
            return
        why = self._refusal(msg)
        if why is not None:
            self._reject(msg, why)
            return
        assert msg.weights is not None
        try:
            net = net_from_bytes(msg.weights)
        except (ValueError, KeyError, TypeError, OSError, zipfile.BadZipFile) as exc:
            self._reject(msg, f"weights do not load as a residual network: {exc}")
            return
        if self.pending is not None:
            self._reject(self.pending[0], f"superseded by version {msg.version} before evaluation")
        self.pending = (msg, net, self.recent.added)
        detail = {"update_id": msg.update_id, "version": msg.version, "recent_hours": len(self.recent)}
        self.emit("RESIDUAL_DEFERRED", PRIORITY, {**detail, "needs_hours": self.min_hours})

    def _refusal(self, msg: ParameterUpdate) -> str | None:
        if msg.weights is None or msg.sha256 is None:
            return "an offer needs weights and their sha256"
        if hashlib.sha256(msg.weights).hexdigest() != msg.sha256:
            return "the weights do not match their sha256"
        if not self._twin():
            return f"the controller ({type(self.ctl).__name__}) runs no twin"
        act = self.residual.active
        if act is not None and act[0] == msg.version:
            return f"version {msg.version} is active already"
        return None

    def _reject(self, msg: ParameterUpdate, reason: str) -> None:
        ev = ActivationEvent(_iso(self.now()), "rejected", msg.version, None, None, reason)
        self.residual.events.append(ev)
        log.warning("residual update %s (version %s) rejected: %s", msg.update_id, msg.version, reason)
        self._emit(ev, msg)

    def _decide(self, msg: ParameterUpdate, net: ResidualNet, hours: int) -> None:
        assert msg.version is not None
        p = self.physics()
        recent = self.recent.arrays(hours)
        self._compared = hours
        try:
            ev = self.residual.consider(msg.version, net, p, recent, _iso(self.now()), self.margin)
        except ValueError as exc:  # no finite comparison in the recent data
            self._reject(msg, str(exc))
            return
        if ev.kind == "activated":
            apply_params(self.ctl, self.residual.params(p))
        self._emit(ev, msg)

    def rollback(self, reason: str) -> ActivationEvent | None:
        """Back to the previous version (the physics when there was none); None (and a
        rejection event) when no version is active."""
        if self.residual.active is None:
            ev = ActivationEvent(_iso(self.now()), "rejected", None, None, None, f"nothing to roll back ({reason})")
            self.residual.events.append(ev)
            self._emit(ev, None)
            return None
        ev = self.residual.rollback(_iso(self.now()), reason)
        apply_params(self.ctl, self.residual.params(self.physics()))
        self._emit(ev, None)
        return ev

    def _emit(self, ev: ActivationEvent, msg: ParameterUpdate | None) -> None:
        act = self.residual.active
        detail = {
            "version": ev.version,
            "candidate_loss": ev.candidate_loss,
            "active_loss": ev.active_loss,
            "reason": ev.reason,
            "active_version": None if act is None else act[0],
            "recent_hours": len(self.recent),
            "hours_compared": self._compared if ev.candidate_loss is not None else 0,
        }
        if msg is not None:
            detail |= {"update_id": msg.update_id, "sha256": msg.sha256}
        self.emit(CODES[ev.kind], PRIORITY, detail)
