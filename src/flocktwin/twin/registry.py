"""Versions of the learned residual and their activation at the edge (issue 14).

:class:`ModelRegistry` (cloud side): a folder of ``v<N>.npz`` networks and an
``index.json`` with, per version, the training data range, the validation scores and the
file's SHA-256. :class:`ActiveResidual` (edge side): the network the twin runs, the previous
one for rollback, and the rule that a candidate becomes active only when it beats the
active model on the edge's own recent data (:func:`recent_loss`); every activation,
rejection and rollback is an :class:`ActivationEvent`. numpy and numba only: no training
library at the edge.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from flocktwin.twin import layout as T
from flocktwin.twin.model import h_batch, simulate
from flocktwin.twin.residual.network import ResidualNet

log = logging.getLogger(__name__)

# the training loss's data scales (twin.training.DATA_SCALE / DATA_REL): K, % RH, ppm, ppm
LOSS_SCALE = np.array([0.3, 2.0, 100.0, 0.5])
LOSS_REL = np.array([0.0, 0.0, 0.0, 0.05])


@dataclass(frozen=True)
class ModelVersion:
    """One registered network: version, creation time, training data range (ISO
    strings), validation scores, file name in the registry and its SHA-256."""

    version: int
    created: str
    data_from: str
    data_to: str
    scores: dict[str, float]
    file: str
    sha256: str


class ModelRegistry:
    """Versioned residual networks in a folder (``index.json`` + ``v<N>.npz``)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self._index = self.root / "index.json"

    def versions(self) -> list[ModelVersion]:
        """Every registered version, oldest first."""
        if not self._index.exists():
            return []
        return [ModelVersion(**v) for v in json.loads(self._index.read_text())]

    def register(
        self, net: ResidualNet, data_from: str, data_to: str, scores: dict[str, float], created: str
    ) -> ModelVersion:
        """Store ``net`` as the next version and return its record."""
        vs = self.versions()
        n = vs[-1].version + 1 if vs else 1
        name = f"v{n}.npz"
        net.save(self.root / name)
        digest = hashlib.sha256((self.root / name).read_bytes()).hexdigest()
        rec = ModelVersion(n, created, data_from, data_to, {k: float(v) for k, v in scores.items()}, name, digest)
        self._index.write_text(json.dumps([asdict(v) for v in [*vs, rec]], indent=2))
        return rec

    def load(self, version: int) -> ResidualNet:
        """The network of ``version``; refuses a file whose SHA-256 differs from the index."""
        rec = next((v for v in self.versions() if v.version == version), None)
        if rec is None:
            raise KeyError(f"no residual version {version} in {self.root}")
        path = self.root / rec.file
        if hashlib.sha256(path.read_bytes()).hexdigest() != rec.sha256:
            raise ValueError(f"residual version {version}: {path} does not match its SHA-256 in the index")
        return ResidualNet.load(path)

    def file_bytes(self, version: int) -> tuple[bytes, str]:
        """The stored ``.npz`` of ``version`` and its SHA-256 (what a ``ParameterUpdate``
        carries); refuses a file that does not match the index."""
        rec = next((v for v in self.versions() if v.version == version), None)
        if rec is None:
            raise KeyError(f"no residual version {version} in {self.root}")
        data = (self.root / rec.file).read_bytes()
        if hashlib.sha256(data).hexdigest() != rec.sha256:
            raise ValueError(f"residual version {version}: {rec.file} does not match its SHA-256 in the index")
        return data, rec.sha256

    def latest(self) -> ModelVersion | None:
        vs = self.versions()
        return vs[-1] if vs else None


def net_from_bytes(data: bytes) -> ResidualNet:
    """A network from the bytes of its ``.npz`` (as :meth:`ResidualNet.load`; no pickles)."""
    with np.load(io.BytesIO(data), allow_pickle=False) as d:
        head = json.loads(str(d["header"]))
        arrays = {k: d[k] for k in d.files if k != "header"}
    return ResidualNet(
        **arrays, heater_kw=head["heater_kw"], tod0=head["tod0"], clip=head["clip"], meta=head.get("meta", {})
    )


def recent_loss(
    p: np.ndarray,
    net: ResidualNet | None,
    X_start: np.ndarray,
    U: np.ndarray,
    W: np.ndarray,
    Y: np.ndarray,
    horizon: int = 60,
    stride: int = 60,
) -> float:
    """The training loss's data term on the edge's recent stream: from the twin's estimate
    X_start[o] (n, NX) at every ``stride`` minutes, predict ``horizon`` minutes with the
    physics (``net`` None) or the hybrid model (context unknown) and compare with the
    measured group means Y[o+1 .. o+horizon]. Dimensionless; lower is better."""
    ph = np.ascontiguousarray(p[: T.NP], dtype=float) if net is None else net.attach(p)
    tot = 0.0
    cnt = 0
    for o in range(0, U.shape[0] - horizon, stride):
        Uo = np.ascontiguousarray(U[o : o + horizon])
        X = simulate(X_start[o], Uo, np.ascontiguousarray(W[o : o + horizon]), ph, 60.0)
        Yp = h_batch(X[1:], ph)
        Ym = Y[o + 1 : o + horizon + 1]
        r = (Yp - Ym) / (LOSS_SCALE + LOSS_REL * np.abs(Ym))
        ok = np.isfinite(r)
        tot += float(np.sum(r[ok] ** 2))
        cnt += int(ok.sum())
    if cnt == 0:
        raise ValueError("recent_loss: no finite comparison in the recent data")
    return tot / cnt


@dataclass(frozen=True)
class ActivationEvent:
    """What the edge did with a residual version: ``activated``, ``rejected`` or
    ``rolled_back``, with the recent-data losses compared (candidate, active)."""

    time: str
    kind: str
    version: int | None
    candidate_loss: float | None
    active_loss: float | None
    reason: str


@dataclass
class ActiveResidual:
    """The edge's residual: the active version (None: physics only), the previous one for
    rollback, and the event log."""

    active: tuple[int, ResidualNet] | None = None
    previous: tuple[int, ResidualNet] | None = None
    events: list[ActivationEvent] = field(default_factory=list)

    def params(self, p: np.ndarray) -> np.ndarray:
        """The parameter vector the twin runs: the physics with the active block, if any."""
        return np.ascontiguousarray(p[: T.NP], dtype=float) if self.active is None else self.active[1].attach(p)

    def consider(
        self,
        version: int,
        net: ResidualNet,
        p: np.ndarray,
        recent: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray],
        now: str,
        margin: float = 0.02,
    ) -> ActivationEvent:
        """Activate ``net`` only if its :func:`recent_loss` on ``recent`` (X_start, U, W, Y)
        is below the active model's by more than ``margin`` (relative); else reject it."""
        cand = recent_loss(p, net, *recent)
        act = recent_loss(p, None if self.active is None else self.active[1], *recent)
        if cand < (1.0 - margin) * act:
            self.previous, self.active = self.active, (version, net)
            why = f"beats the active model by {1 - cand / act:.1%}"
            ev = ActivationEvent(now, "activated", version, cand, act, why)
        else:
            ev = ActivationEvent(now, "rejected", version, cand, act, f"does not beat the active model by {margin:.0%}")
        self.events.append(ev)
        log.info("residual version %d %s: %s", version, ev.kind, ev.reason)
        return ev

    def rollback(self, now: str, reason: str = "operator") -> ActivationEvent:
        """Return to the previous version (or to the physics when there is none)."""
        was = None if self.active is None else self.active[0]
        self.active, self.previous = self.previous, None
        ev = ActivationEvent(
            now, "rolled_back", None if self.active is None else self.active[0], None, None, f"from {was}: {reason}"
        )
        self.events.append(ev)
        return ev
