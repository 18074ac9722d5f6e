"""A poor rural 4G link in simulated time (no sockets): message loss, latency, a
bandwidth limit and outages. Wire bytes include per-message protocol overhead."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# per-message overhead on the wire: MQTT PUBLISH header and topic (~40 B), PUBACK (4 B),
# TCP/IP headers (40 B each way), TLS record (29 B)
OVERHEAD_BYTES = 40 + 4 + 80 + 29


@dataclass
class SimLink:
    rng: np.random.Generator
    loss: float = 0.10
    latency_s: tuple[float, float] = (0.05, 0.5)
    bandwidth_bps: float = 2e6
    outages: list[tuple[float, float]] = field(default_factory=list)
    bytes_on_wire: int = 0
    messages: int = 0
    lost: int = 0
    _busy_until: float = 0.0

    def up(self, t: float) -> bool:
        return not any(a <= t < b for a, b in self.outages)

    def send(self, t: float, payload_bytes: int) -> float | None:
        """Transmit at time t; returns the arrival time, or None if lost or the link is down.
        Bytes count whenever the link is up (a lost message still used the air)."""
        if not self.up(t):
            return None
        size = payload_bytes + OVERHEAD_BYTES
        start = max(t, self._busy_until)
        self._busy_until = start + 8.0 * size / self.bandwidth_bps
        self.bytes_on_wire += size
        self.messages += 1
        if self.rng.random() < self.loss:
            self.lost += 1
            return None
        return self._busy_until + float(self.rng.uniform(*self.latency_s))
