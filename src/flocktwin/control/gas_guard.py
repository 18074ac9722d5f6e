"""A conservative rule for a gas measured by only two sensors.

With two sensors of one gas, a drift on either cannot be told from the other: there is no
third to vote, and the EKF's consistency check needs three (twin/ekf.py). Averaging the two
would hide half the drift of a sensor that reads low. So while the two disagree by more
than their datasheet allows, the welfare constraint is held against the higher reading
(the bound is tightened by that reading's excess over the estimate, never loosened), and
a maintenance event names both channels. The disagreement is judged on each channel's
slow mean (exponential, ``tau_s``), must last ``sustain_s`` to raise the event, and ends
with hysteresis (half the threshold for ``sustain_s``), so that noise and one-off spikes
do neither.

Pure step function (:func:`guard_step`) plus a thin stateful class (:class:`TwoSensorGuard`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

TAU_S = 900.0  # slow mean: 15 min, well above the sensors' 40-60 s response
SUSTAIN_S = 3600.0  # a disagreement must last an hour to be one (and an agreement to end it)
ACCURACY_MULTIPLE = 3.0  # two calibrated sensors differ by at most 2x their accuracy; 3x is a fault
RELATIVE = 0.15  # ...or by 15 % of the reading: sensitivity drift and the 10 m between the nodes


@dataclass(frozen=True)
class GuardEvent:
    """A maintenance event: the two sensors of a gas began or stopped disagreeing."""

    t_s: float
    code: str  # "GAS_SENSORS_DISAGREE" or "GAS_SENSORS_AGREE"
    channels: tuple[str, str]
    difference: float  # higher slow mean minus lower [unit]


def threshold(accuracy: float, level: float) -> float:
    """Disagreement beyond which two sensors of one gas are not both right. [unit]

    accuracy: datasheet accuracy, +- [unit]; level: the higher slow mean [unit]."""
    return max(ACCURACY_MULTIPLE * accuracy, RELATIVE * abs(level))


def guard_step(
    mean: np.ndarray, seen: np.ndarray, y: np.ndarray, dt: float, tau_s: float = TAU_S
) -> tuple[np.ndarray, np.ndarray]:
    """Advance the two channels' slow means by one sample ``y`` (NaN keeps the mean).

    mean, seen: current means and whether each has a value; dt: sample step [s].
    Returns (mean, seen), new arrays."""
    a = 1.0 - math.exp(-dt / tau_s)
    m = mean.copy()
    s = seen.copy()
    for i in range(2):
        v = y[i]
        if np.isnan(v):
            continue
        m[i] = v if not s[i] else m[i] + a * (v - m[i])
        s[i] = True
    return m, s


@dataclass
class TwoSensorGuard:
    """The rule for one gas with exactly two channels (see the module docstring)."""

    channels: tuple[str, str]
    accuracy: float
    state_index: int  # where the twin state holds this gas
    mean: np.ndarray = field(default_factory=lambda: np.zeros(2))
    seen: np.ndarray = field(default_factory=lambda: np.zeros(2, dtype=bool))
    active: bool = False
    since: float | None = None  # when the current condition (toward a change) began [s]
    t_last: float | None = None
    events: list[GuardEvent] = field(default_factory=list)

    def observe(self, t: np.ndarray, y: np.ndarray) -> None:
        """Samples ``y`` (n, 2) of the two channels at times ``t`` (n,) [s]."""
        for k in range(t.shape[0]):
            dt = 1.0 if self.t_last is None else max(float(t[k]) - self.t_last, 0.0)
            self.t_last = float(t[k])
            self.mean, self.seen = guard_step(self.mean, self.seen, y[k], dt)
            self._judge(float(t[k]))

    def _judge(self, t: float) -> None:
        if not self.seen.all():
            return
        diff = abs(self.mean[0] - self.mean[1])
        thr = threshold(self.accuracy, float(self.mean.max()))
        toward = diff > thr if not self.active else diff < 0.5 * thr
        if not toward:
            self.since = None
            return
        self.since = t if self.since is None else self.since
        if t - self.since >= SUSTAIN_S:
            self.active = not self.active
            self.since = None
            code = "GAS_SENSORS_DISAGREE" if self.active else "GAS_SENSORS_AGREE"
            self.events.append(GuardEvent(t_s=t, code=code, channels=self.channels, difference=float(diff)))

    def margin(self, x: np.ndarray) -> float:
        """How far the welfare bound of this gas is tightened over the whole horizon: the
        higher slow mean's excess over the estimate while the two disagree, else 0. [unit]

        A margin on the bound, not a raised initial state: the twin's emission estimate
        follows the averaged sensors, so a raised state alone would decay back within the
        horizon and the constraint would bind on nothing."""
        if not self.active:
            return 0.0
        return max(float(self.mean.max()) - float(x[self.state_index]), 0.0)


def guards_for(names: list[str], groups: dict[str, tuple[float, int]]) -> list[TwoSensorGuard]:
    """A guard for every gas prefix (``"nh3_"`` -> (accuracy, state index)) measured by
    exactly two channels among ``names``."""
    out = []
    for prefix, (acc, idx) in groups.items():
        chans = [n for n in names if n.startswith(prefix)]
        if len(chans) == 2:
            out.append(TwoSensorGuard(channels=(chans[0], chans[1]), accuracy=acc, state_index=idx))
    return out
