"""Users, roles, passwords, tokens and the audit log.

Roles:

- ``admin``: everything an integrator may, plus users, grants and the audit log;
- ``integrator``: every farm, read and write (plans, alerts, flocks, reports, farms);
- ``manager``: the farms granted to them, read and write;
- ``veterinarian``: the farms granted to them, read-only, welfare data only (state,
  history, flock welfare figures, alerts, reports; no plans, scenarios, energy or costs).

Passwords are hashed with argon2id (argon2-cffi). A token is 32 random bytes
(URL-safe), handed out once; the store keeps only its SHA-256 and its expiry, so a leaked
database yields no usable token, and tokens can be revoked. Every write is audited:
who, when (the service's clock), what, on which target, from where.
"""

from __future__ import annotations

import hashlib
import json
import secrets
from dataclasses import dataclass
from enum import StrEnum
from typing import Any

import sqlalchemy as sa
from argon2 import PasswordHasher
from argon2.exceptions import InvalidHashError, VerificationError, VerifyMismatchError
from sqlalchemy.engine import Connection

from flocktwin.cloud import db


class Role(StrEnum):
    ADMIN = "admin"
    INTEGRATOR = "integrator"
    MANAGER = "manager"
    VETERINARIAN = "veterinarian"


class AuthError(Exception):
    """Not authenticated (401); the message is safe to show."""


class ForbiddenError(Exception):
    """Authenticated, not allowed (403); the message says what the role lacks."""


@dataclass(frozen=True)
class Principal:
    """The authenticated user of a request."""

    user_id: int
    username: str
    role: Role
    farms: frozenset[str]  # the granted farms (all farms for admin and integrator)
    all_farms: bool
    token_expires_at: float = 0.0

    def can_see(self, farm: str) -> bool:
        return self.all_farms or farm in self.farms

    @property
    def can_write(self) -> bool:
        return self.role is not Role.VETERINARIAN

    @property
    def is_admin(self) -> bool:
        return self.role is Role.ADMIN

    @property
    def sees_costs(self) -> bool:
        """Energy, costs and the plans are management data, not welfare data."""
        return self.role is not Role.VETERINARIAN

    def require_write(self, what: str) -> None:
        if not self.can_write:
            raise ForbiddenError(f"the {self.role.value} role is read-only: it cannot {what}")

    def require_admin(self, what: str) -> None:
        if not self.is_admin:
            raise ForbiddenError(f"only an admin can {what}")

    def require_integrator(self, what: str) -> None:
        if self.role not in (Role.ADMIN, Role.INTEGRATOR):
            raise ForbiddenError(f"only an integrator or admin can {what}")

    def require_management(self, what: str) -> None:
        if not self.sees_costs:
            raise ForbiddenError(f"the {self.role.value} role sees welfare data only: it cannot {what}")


class Passwords:
    """argon2id hashing; ``verify`` also answers whether the hash needs an upgrade."""

    def __init__(self, time_cost: int = 3, memory_kib: int = 65536) -> None:
        self._ph = PasswordHasher(time_cost=time_cost, memory_cost=memory_kib, parallelism=1)
        self._dummy_hash: str | None = None

    @property
    def _dummy(self) -> str:
        if self._dummy_hash is None:  # made on first use: it costs one full hash
            self._dummy_hash = self._ph.hash(secrets.token_hex(16))
        return self._dummy_hash

    def hash(self, password: str) -> str:
        return self._ph.hash(password)

    def verify(self, stored: str | None, password: str) -> bool:
        """True when ``password`` matches; with no stored hash (an unknown user) the same
        work is done against a dummy hash, so timing does not tell who exists."""
        try:
            return self._ph.verify(stored or self._dummy, password) and stored is not None
        except (VerifyMismatchError, VerificationError, InvalidHashError):
            return False

    def needs_rehash(self, stored: str) -> bool:
        return self._ph.check_needs_rehash(stored)


def token_hash(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()


def new_token() -> str:
    return secrets.token_urlsafe(32)


def audit(
    conn: Connection,
    at: float,
    who: Principal | None,
    action: str,
    target: str = "",
    detail: dict[str, Any] | None = None,
    remote: str = "",
    username: str | None = None,
) -> None:
    """One line of the audit log, in the caller's transaction (a write and its audit line
    commit together or not at all)."""
    conn.execute(
        sa.insert(db.audit).values(
            at=at,
            user_id=None if who is None else who.user_id,
            username=(who.username if who is not None else username or "-")[:64],
            action=action,
            target=target,
            detail_json=json.dumps(detail or {}, separators=(",", ":"), default=str),
            remote=remote[:64],
        )
    )


def principal_for(conn: Connection, token: str, now: float) -> Principal:
    """The user a bearer token belongs to; AuthError when it is unknown, revoked or
    expired, or the user is disabled."""
    row = conn.execute(
        sa.select(db.tokens.c.expires_at, db.tokens.c.revoked, db.users)
        .join(db.users, db.users.c.id == db.tokens.c.user_id)
        .where(db.tokens.c.token_hash == token_hash(token))
    ).first()
    if row is None or row.revoked:
        raise AuthError("unknown or revoked token")
    if row.expires_at <= now:
        raise AuthError("the token has expired; ask for a new one at POST /api/v1/token")
    if row.disabled:
        raise AuthError("this user is disabled")
    return load_principal(conn, row.id, row.username, Role(row.role), row.expires_at)


def load_principal(conn: Connection, user_id: int, username: str, role: Role, expires_at: float = 0.0) -> Principal:
    all_farms = role in (Role.ADMIN, Role.INTEGRATOR)
    farms = conn.execute(sa.select(db.farm_access.c.farm_id).where(db.farm_access.c.user_id == user_id)).scalars()
    return Principal(user_id, username, role, frozenset(farms), all_farms, expires_at)


def issue_token(conn: Connection, user_id: int, now: float, ttl_s: float) -> tuple[str, float]:
    """A new token for the user: (token, expiry). Expired tokens of the user are purged."""
    conn.execute(sa.delete(db.tokens).where(db.tokens.c.user_id == user_id, db.tokens.c.expires_at <= now))
    tok = new_token()
    exp = now + ttl_s
    conn.execute(
        sa.insert(db.tokens).values(token_hash=token_hash(tok), user_id=user_id, issued_at=now, expires_at=exp)
    )
    return tok, exp


def revoke_token(conn: Connection, token: str) -> bool:
    res = conn.execute(sa.update(db.tokens).where(db.tokens.c.token_hash == token_hash(token)).values(revoked=True))
    return res.rowcount > 0
