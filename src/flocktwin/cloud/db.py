"""The cloud's schema (SQLAlchemy Core) and its migrations (Alembic).

One database holds everything: the edge records and their watermarks (written by
:class:`flocktwin.cloud.store.CloudStore`, which the ingester uses), and the
application's tables: users, tokens, farm grants, farms and houses (with each house's
blueprint), flocks and their daily records, alerts and the escalation chain, plans and
overrides, reports and the audit log. Times are seconds since the epoch (as in the
records). The tables here are the application's view; the migrations in
``cloud/migrations/versions`` create them, and a test checks the two agree on SQLite
and on PostgreSQL.
"""

from __future__ import annotations

from pathlib import Path

import sqlalchemy as sa
from sqlalchemy.engine import Engine

metadata = sa.MetaData()

records = sa.Table(
    "records",
    metadata,
    sa.Column("farm", sa.Text, primary_key=True),
    sa.Column("stream", sa.Text, primary_key=True),
    sa.Column("seq", sa.BigInteger, primary_key=True, autoincrement=False),
    sa.Column("kind", sa.Integer, nullable=False),
    sa.Column("t", sa.Float(precision=53), nullable=False),
    sa.Column("body", sa.Text, nullable=False),
    sa.Index("ix_records_farm_kind_t", "farm", "kind", "t"),
    sa.Index("ix_records_farm_stream_t", "farm", "stream", "t"),
)

watermarks = sa.Table(
    "watermarks",
    metadata,
    sa.Column("farm", sa.Text, primary_key=True),
    sa.Column("stream", sa.Text, primary_key=True),
    sa.Column("wm", sa.BigInteger, nullable=False),
)

users = sa.Table(
    "users",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("username", sa.String(64), nullable=False, unique=True),
    sa.Column("password_hash", sa.Text, nullable=False),
    sa.Column("role", sa.String(16), nullable=False),
    sa.Column("full_name", sa.Text, nullable=False, server_default=""),
    sa.Column("email", sa.Text, nullable=False, server_default=""),
    sa.Column("disabled", sa.Boolean, nullable=False, server_default=sa.false()),
    sa.Column("created_at", sa.Float(precision=53), nullable=False),
)

tokens = sa.Table(
    "tokens",
    metadata,
    sa.Column("token_hash", sa.String(64), primary_key=True),
    sa.Column("user_id", sa.Integer, sa.ForeignKey("users.id", ondelete="CASCADE"), nullable=False),
    sa.Column("issued_at", sa.Float(precision=53), nullable=False),
    sa.Column("expires_at", sa.Float(precision=53), nullable=False),
    sa.Column("revoked", sa.Boolean, nullable=False, server_default=sa.false()),
    sa.Index("ix_tokens_user", "user_id"),
)

farms = sa.Table(
    "farms",
    metadata,
    sa.Column("id", sa.String(64), primary_key=True),  # the edge's farm id (MQTT topics, records)
    sa.Column("name", sa.Text, nullable=False),
    sa.Column("created_at", sa.Float(precision=53), nullable=False),
    sa.Column("last_contact", sa.Float(precision=53), nullable=True),  # the cloud's clock [s]
    sa.Column("last_record_t", sa.Float(precision=53), nullable=True),  # the records' clock [s]
    sa.Column("utc_offset_h", sa.Float, nullable=False, server_default="0"),
)

houses = sa.Table(
    "houses",
    metadata,
    sa.Column("farm_id", sa.String(64), sa.ForeignKey("farms.id", ondelete="CASCADE"), primary_key=True),
    sa.Column("id", sa.String(64), primary_key=True),
    sa.Column("name", sa.Text, nullable=False),
    sa.Column("design_json", sa.Text, nullable=False),  # the blueprint (HouseDesign)
)

farm_access = sa.Table(
    "farm_access",
    metadata,
    sa.Column("user_id", sa.Integer, sa.ForeignKey("users.id", ondelete="CASCADE"), primary_key=True),
    sa.Column("farm_id", sa.String(64), sa.ForeignKey("farms.id", ondelete="CASCADE"), primary_key=True),
)

flocks = sa.Table(
    "flocks",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("farm_id", sa.String(64), sa.ForeignKey("farms.id", ondelete="CASCADE"), nullable=False),
    sa.Column("house_id", sa.String(64), nullable=False),
    sa.Column("name", sa.Text, nullable=False),
    sa.Column("strain", sa.Text, nullable=False),
    sa.Column("birds_placed", sa.Integer, nullable=False),
    sa.Column("placed_at", sa.Float(precision=53), nullable=False),  # the records' clock [s]
    sa.Column("ended_at", sa.Float(precision=53), nullable=True),
    sa.Index("ix_flocks_farm", "farm_id"),
)

flock_daily = sa.Table(
    "flock_daily",
    metadata,
    sa.Column("flock_id", sa.Integer, sa.ForeignKey("flocks.id", ondelete="CASCADE"), primary_key=True),
    sa.Column("day", sa.Integer, primary_key=True, autoincrement=False),
    sa.Column("mortality", sa.Integer, nullable=False, server_default="0"),
    sa.Column("culls", sa.Integer, nullable=False, server_default="0"),
    sa.Column("feed_kg", sa.Float, nullable=True),
    sa.Column("weight_kg", sa.Float, nullable=True),
    sa.Column("recorded_by", sa.Integer, sa.ForeignKey("users.id", ondelete="SET NULL"), nullable=True),
    sa.Column("recorded_at", sa.Float(precision=53), nullable=False),
)

alerts = sa.Table(
    "alerts",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("farm_id", sa.String(64), sa.ForeignKey("farms.id", ondelete="CASCADE"), nullable=False),
    sa.Column("code", sa.String(64), nullable=False),
    sa.Column("severity", sa.String(16), nullable=False),  # critical, major, minor, info
    sa.Column("status", sa.String(16), nullable=False),  # open, acknowledged, cleared
    sa.Column("title", sa.Text, nullable=False),
    sa.Column("detail_json", sa.Text, nullable=False, server_default="{}"),
    sa.Column("raised_at", sa.Float(precision=53), nullable=False),  # the records' clock [s]
    sa.Column("cleared_at", sa.Float(precision=53), nullable=True),
    sa.Column("source", sa.String(16), nullable=False),  # edge, cloud, manual
    # what raised it, unique per farm: "events#12" for an edge event (exactly once after
    # replays and restarts); a rule's key for cloud alerts
    sa.Column("source_key", sa.String(128), nullable=True),
    sa.Column("dedup_key", sa.String(128), nullable=True),  # for the rules: one open alert per key
    sa.Column("acked_by", sa.Integer, sa.ForeignKey("users.id", ondelete="SET NULL"), nullable=True),
    sa.Column("acked_at", sa.Float(precision=53), nullable=True),  # the cloud's clock [s]
    sa.Column("ack_note", sa.Text, nullable=True),
    sa.Column("escalation_level", sa.Integer, nullable=False, server_default="0"),
    sa.Column("escalated_at", sa.Float(precision=53), nullable=True),
    sa.UniqueConstraint("farm_id", "source_key", name="uq_alerts_source"),
    sa.Index("ix_alerts_farm_status", "farm_id", "status"),
)

escalation_contacts = sa.Table(
    "escalation_contacts",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("farm_id", sa.String(64), sa.ForeignKey("farms.id", ondelete="CASCADE"), nullable=False),
    sa.Column("position", sa.Integer, nullable=False),
    sa.Column("name", sa.Text, nullable=False),
    sa.Column("channel", sa.String(16), nullable=False),  # email, webhook
    sa.Column("address", sa.Text, nullable=False),
    sa.Column("after_min", sa.Float, nullable=False, server_default="30"),
    sa.UniqueConstraint("farm_id", "position", name="uq_escalation_position"),
)

plans = sa.Table(
    "plans",
    metadata,
    sa.Column("id", sa.String(64), primary_key=True),  # the plan_id the edge reports back
    sa.Column("farm_id", sa.String(64), sa.ForeignKey("farms.id", ondelete="CASCADE"), nullable=False),
    sa.Column("submitted_by", sa.Integer, sa.ForeignKey("users.id", ondelete="SET NULL"), nullable=True),
    sa.Column("submitted_at", sa.Float(precision=53), nullable=False),  # the cloud's clock [s]
    sa.Column("t_start", sa.Float(precision=53), nullable=False),
    sa.Column("step_s", sa.Float, nullable=False),
    sa.Column("setpoints_json", sa.Text, nullable=False),
    sa.Column("override", sa.Boolean, nullable=False),
    # refused (by the cloud's check), sent, accepted / rejected (by the edge), undelivered
    sa.Column("status", sa.String(16), nullable=False),
    sa.Column("reason", sa.Text, nullable=False, server_default=""),
    sa.Column("edge_t", sa.Float(precision=53), nullable=True),  # the edge's answer [s]
    sa.Index("ix_plans_farm", "farm_id", "submitted_at"),
)

reports = sa.Table(
    "reports",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("farm_id", sa.String(64), sa.ForeignKey("farms.id", ondelete="CASCADE"), nullable=False),
    sa.Column("flock_id", sa.Integer, sa.ForeignKey("flocks.id", ondelete="SET NULL"), nullable=True),
    sa.Column("kind", sa.String(32), nullable=False),  # welfare (EU 2007/43/EC), ...
    sa.Column("status", sa.String(16), nullable=False),  # requested, ready, failed
    sa.Column("created_by", sa.Integer, sa.ForeignKey("users.id", ondelete="SET NULL"), nullable=True),
    sa.Column("created_at", sa.Float(precision=53), nullable=False),
    sa.Column("params_json", sa.Text, nullable=False, server_default="{}"),
    sa.Column("content_type", sa.String(64), nullable=True),
    sa.Column("content", sa.LargeBinary, nullable=True),
    sa.Column("sha256", sa.String(64), nullable=True),
    sa.Index("ix_reports_farm", "farm_id"),
)

audit = sa.Table(
    "audit",
    metadata,
    sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("at", sa.Float(precision=53), nullable=False),  # the cloud's clock [s]
    sa.Column("user_id", sa.Integer, nullable=True),  # kept when the user is deleted
    sa.Column("username", sa.String(64), nullable=False),
    sa.Column("action", sa.String(64), nullable=False),
    sa.Column("target", sa.Text, nullable=False, server_default=""),
    sa.Column("detail_json", sa.Text, nullable=False, server_default="{}"),
    sa.Column("remote", sa.String(64), nullable=False, server_default=""),
    sa.Index("ix_audit_at", "at"),
)

MIGRATIONS = Path(__file__).parent / "migrations"


def is_postgres(url: str) -> bool:
    return url.startswith(("postgresql://", "postgres://", "postgresql+psycopg://"))


def sqlalchemy_url(url: str) -> str:
    """The store option (a SQLite path, ``sqlite:///…`` or ``postgresql://…``) as a
    SQLAlchemy URL with the psycopg 3 driver."""
    if url.startswith("postgresql+psycopg://"):
        return url
    if url.startswith(("postgresql://", "postgres://")):
        return "postgresql+psycopg://" + url.split("://", 1)[1]
    if url.startswith("sqlite://"):
        return url
    return f"sqlite:///{url}"


def make_engine(url: str) -> Engine:
    """An engine for the store; SQLite in WAL mode with foreign keys on, as the ingester's
    connection (``CloudStore``) uses it."""
    eng = sa.create_engine(sqlalchemy_url(url), pool_pre_ping=True)
    if eng.dialect.name == "sqlite":

        @sa.event.listens_for(eng, "connect")
        def _pragmas(dbapi_conn, _record) -> None:  # type: ignore[no-untyped-def]
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA journal_mode=WAL")
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA busy_timeout=10000")
            cur.close()

    return eng


def _alembic_config(engine: Engine):  # type: ignore[no-untyped-def]
    from alembic.config import Config

    cfg = Config()
    cfg.set_main_option("script_location", str(MIGRATIONS))
    cfg.attributes["engine"] = engine
    return cfg


def upgrade(engine: Engine, revision: str = "head") -> None:
    """Bring the schema to ``revision`` (creating it from nothing on an empty database;
    the records and watermarks of a store made before the migrations are kept)."""
    from alembic import command

    command.upgrade(_alembic_config(engine), revision)


def downgrade(engine: Engine, revision: str = "base") -> None:
    from alembic import command

    command.downgrade(_alembic_config(engine), revision)


def current_revision(engine: Engine) -> str | None:
    from alembic.runtime.migration import MigrationContext

    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def head_revision() -> str:
    from alembic.script import ScriptDirectory

    head = ScriptDirectory.from_config(_alembic_config(None)).get_current_head()  # type: ignore[arg-type]
    assert head is not None
    return head
