"""Escalation: an alert nobody acknowledges goes, in turn, to the contacts of the farm's
chain, by e-mail (SMTP) or webhook (an HTTP POST of JSON).

The first contact is told at the first ``tick`` after the alert is raised; each next one
when the alert is still open ``after_min`` minutes (the previous contact's) after the
previous notification, on the cloud's clock. An acknowledgement stops the chain; so
does its end. A delivery that fails is logged and tried again at the next tick (the level
moves only on success). Every notification is audited (``alert.notify``).
"""

from __future__ import annotations

import json
import logging
import smtplib
import urllib.request
from dataclasses import dataclass
from email.message import EmailMessage
from typing import Any

import sqlalchemy as sa
from sqlalchemy.engine import Connection

from flocktwin.cloud import db
from flocktwin.cloud.alerts import OPEN
from flocktwin.cloud.auth import audit

log = logging.getLogger(__name__)
CHANNELS = ("email", "webhook")


class EscalationError(ValueError):
    """A contact chain that cannot work (422)."""


@dataclass(frozen=True)
class Mailer:
    """SMTP without authentication (a local relay) or with it."""

    host: str = "127.0.0.1"
    port: int = 25
    sender: str = "flocktwin@localhost"
    username: str | None = None
    password: str | None = None
    timeout_s: float = 10.0

    def send(self, to: str, subject: str, body: str) -> None:
        msg = EmailMessage()
        msg["From"], msg["To"], msg["Subject"] = self.sender, to, subject
        msg.set_content(body)
        with smtplib.SMTP(self.host, self.port, timeout=self.timeout_s) as s:
            if self.username:
                s.starttls()
                s.login(self.username, self.password or "")
            s.send_message(msg)


def post_json(url: str, payload: dict[str, Any], timeout_s: float = 10.0) -> None:
    if not url.startswith(("http://", "https://")):
        raise EscalationError(f"webhook {url!r}: only http:// and https:// URLs")
    req = urllib.request.Request(
        url, data=json.dumps(payload).encode(), headers={"Content-Type": "application/json"}, method="POST"
    )
    with urllib.request.urlopen(req, timeout=timeout_s) as r:  # the scheme is checked above
        if r.status >= 300:
            raise OSError(f"webhook {url} answered {r.status}")


def set_chain(conn: Connection, farm: str, contacts: list[dict[str, Any]]) -> None:
    """Replace the farm's chain (position = order given)."""
    for c in contacts:
        if c["channel"] not in CHANNELS:
            raise EscalationError(f"channel {c['channel']!r}: one of {', '.join(CHANNELS)}")
        if c["channel"] == "webhook" and not str(c["address"]).startswith(("http://", "https://")):
            raise EscalationError(f"webhook address {c['address']!r}: an http:// or https:// URL")
        if c["channel"] == "email" and "@" not in str(c["address"]):
            raise EscalationError(f"e-mail address {c['address']!r}: no '@'")
    conn.execute(sa.delete(db.escalation_contacts).where(db.escalation_contacts.c.farm_id == farm))
    for i, c in enumerate(contacts, start=1):
        conn.execute(
            sa.insert(db.escalation_contacts).values(
                farm_id=farm,
                position=i,
                name=c["name"],
                channel=c["channel"],
                address=c["address"],
                after_min=float(c.get("after_min", 30.0)),
            )
        )


def chain(conn: Connection, farm: str) -> list[dict[str, Any]]:
    e = db.escalation_contacts.c
    rows = conn.execute(sa.select(db.escalation_contacts).where(e.farm_id == farm).order_by(e.position))
    return [dict(r._mapping) for r in rows]


class Escalator:
    """``tick(conn, now)`` notifies whoever is due (see the module docstring)."""

    def __init__(self, mailer: Mailer | None = None, dashboard_url: str = "") -> None:
        self.mailer = mailer or Mailer()
        self.dashboard_url = dashboard_url
        self.failures = 0

    def _deliver(self, contact: dict[str, Any], alert: dict[str, Any]) -> None:
        subject = f"[flocktwin {alert['severity']}] {alert['farm_id']}: {alert['title']}"
        link = f"{self.dashboard_url}/alerts" if self.dashboard_url else "/alerts"
        body = (
            f"{alert['title']}\nfarm {alert['farm_id']}, raised at {alert['raised_at']:.0f} (records' clock),"
            f" not acknowledged; escalation level {contact['position']}.\nAcknowledge: {link}\n"
        )
        if contact["channel"] == "email":
            self.mailer.send(contact["address"], subject, body)
        else:
            post_json(contact["address"], {
                "alert_id": alert["id"], "farm": alert["farm_id"], "code": alert["code"],
                "severity": alert["severity"], "title": alert["title"], "raised_at": alert["raised_at"],
                "level": contact["position"], "contact": contact["name"], "acknowledge": link,
            })  # fmt: skip

    def tick(self, conn: Connection, now: float) -> list[tuple[int, str]]:
        """Notify the due contacts; (alert id, contact name) of each notification sent."""
        a = db.alerts.c
        sent = []
        rows = conn.execute(sa.select(db.alerts).where(a.status == OPEN).order_by(a.id)).all()
        chains: dict[str, list[dict[str, Any]]] = {}
        for r in rows:
            al = dict(r._mapping)
            ch = chains.setdefault(al["farm_id"], chain(conn, al["farm_id"]))
            level = int(al["escalation_level"])
            if level >= len(ch):
                continue
            if level > 0 and now < float(al["escalated_at"]) + 60.0 * float(ch[level - 1]["after_min"]):
                continue
            contact = ch[level]
            try:
                self._deliver(contact, al)
            except (OSError, EscalationError, smtplib.SMTPException) as exc:
                self.failures += 1
                log.warning("escalation of alert %d to %s (%s) failed: %s", al["id"], contact["name"],
                            contact["channel"], exc)  # fmt: skip
                continue
            conn.execute(
                sa.update(db.alerts).where(a.id == al["id"]).values(escalation_level=level + 1, escalated_at=now)
            )
            audit(conn, now, None, "alert.notify", f"alert/{al['id']}",
                  {"contact": contact["name"], "channel": contact["channel"], "level": level + 1},
                  username="escalation")  # fmt: skip
            sent.append((int(al["id"]), str(contact["name"])))
        return sent
