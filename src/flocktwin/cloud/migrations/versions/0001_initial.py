"""The first schema: records and watermarks (kept when a store made before the
migrations already has them), users and tokens, farms, houses and grants, flocks and
their daily records, alerts and escalation contacts, plans, reports, audit.

Revision ID: 0001
Revises:
Create Date: 2026-01-01
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None

F = sa.Float(precision=53)


def upgrade() -> None:
    # the ingester's tables: CloudStore created them before there were migrations
    op.create_table(
        "records",
        sa.Column("farm", sa.Text, primary_key=True),
        sa.Column("stream", sa.Text, primary_key=True),
        sa.Column("seq", sa.BigInteger, primary_key=True, autoincrement=False),
        sa.Column("kind", sa.Integer, nullable=False),
        sa.Column("t", F, nullable=False),
        sa.Column("body", sa.Text, nullable=False),
        if_not_exists=True,
    )
    op.create_index("ix_records_farm_kind_t", "records", ["farm", "kind", "t"], if_not_exists=True)
    op.create_index("ix_records_farm_stream_t", "records", ["farm", "stream", "t"], if_not_exists=True)
    op.create_table(
        "watermarks",
        sa.Column("farm", sa.Text, primary_key=True),
        sa.Column("stream", sa.Text, primary_key=True),
        sa.Column("wm", sa.BigInteger, nullable=False),
        if_not_exists=True,
    )
    op.create_table(
        "users",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("username", sa.String(64), nullable=False, unique=True),
        sa.Column("password_hash", sa.Text, nullable=False),
        sa.Column("role", sa.String(16), nullable=False),
        sa.Column("full_name", sa.Text, nullable=False, server_default=""),
        sa.Column("email", sa.Text, nullable=False, server_default=""),
        sa.Column("disabled", sa.Boolean, nullable=False, server_default=sa.false()),
        sa.Column("created_at", F, nullable=False),
    )
    op.create_table(
        "tokens",
        sa.Column("token_hash", sa.String(64), primary_key=True),
        sa.Column("user_id", sa.Integer, sa.ForeignKey("users.id", ondelete="CASCADE"), nullable=False),
        sa.Column("issued_at", F, nullable=False),
        sa.Column("expires_at", F, nullable=False),
        sa.Column("revoked", sa.Boolean, nullable=False, server_default=sa.false()),
    )
    op.create_index("ix_tokens_user", "tokens", ["user_id"])
    op.create_table(
        "farms",
        sa.Column("id", sa.String(64), primary_key=True),
        sa.Column("name", sa.Text, nullable=False),
        sa.Column("created_at", F, nullable=False),
        sa.Column("last_contact", F, nullable=True),
        sa.Column("last_record_t", F, nullable=True),
        sa.Column("utc_offset_h", sa.Float, nullable=False, server_default="0"),
    )
    op.create_table(
        "houses",
        sa.Column("farm_id", sa.String(64), sa.ForeignKey("farms.id", ondelete="CASCADE"), primary_key=True),
        sa.Column("id", sa.String(64), primary_key=True),
        sa.Column("name", sa.Text, nullable=False),
        sa.Column("design_json", sa.Text, nullable=False),
    )
    op.create_table(
        "farm_access",
        sa.Column("user_id", sa.Integer, sa.ForeignKey("users.id", ondelete="CASCADE"), primary_key=True),
        sa.Column("farm_id", sa.String(64), sa.ForeignKey("farms.id", ondelete="CASCADE"), primary_key=True),
    )
    op.create_table(
        "flocks",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("farm_id", sa.String(64), sa.ForeignKey("farms.id", ondelete="CASCADE"), nullable=False),
        sa.Column("house_id", sa.String(64), nullable=False),
        sa.Column("name", sa.Text, nullable=False),
        sa.Column("strain", sa.Text, nullable=False),
        sa.Column("birds_placed", sa.Integer, nullable=False),
        sa.Column("placed_at", F, nullable=False),
        sa.Column("ended_at", F, nullable=True),
    )
    op.create_index("ix_flocks_farm", "flocks", ["farm_id"])
    op.create_table(
        "flock_daily",
        sa.Column("flock_id", sa.Integer, sa.ForeignKey("flocks.id", ondelete="CASCADE"), primary_key=True),
        sa.Column("day", sa.Integer, primary_key=True, autoincrement=False),
        sa.Column("mortality", sa.Integer, nullable=False, server_default="0"),
        sa.Column("culls", sa.Integer, nullable=False, server_default="0"),
        sa.Column("feed_kg", sa.Float, nullable=True),
        sa.Column("weight_kg", sa.Float, nullable=True),
        sa.Column("recorded_by", sa.Integer, sa.ForeignKey("users.id", ondelete="SET NULL"), nullable=True),
        sa.Column("recorded_at", F, nullable=False),
    )
    op.create_table(
        "alerts",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("farm_id", sa.String(64), sa.ForeignKey("farms.id", ondelete="CASCADE"), nullable=False),
        sa.Column("code", sa.String(64), nullable=False),
        sa.Column("severity", sa.String(16), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("title", sa.Text, nullable=False),
        sa.Column("detail_json", sa.Text, nullable=False, server_default="{}"),
        sa.Column("raised_at", F, nullable=False),
        sa.Column("cleared_at", F, nullable=True),
        sa.Column("source", sa.String(16), nullable=False),
        sa.Column("source_key", sa.String(128), nullable=True),
        sa.Column("dedup_key", sa.String(128), nullable=True),
        sa.Column("acked_by", sa.Integer, sa.ForeignKey("users.id", ondelete="SET NULL"), nullable=True),
        sa.Column("acked_at", F, nullable=True),
        sa.Column("ack_note", sa.Text, nullable=True),
        sa.Column("escalation_level", sa.Integer, nullable=False, server_default="0"),
        sa.Column("escalated_at", F, nullable=True),
        sa.UniqueConstraint("farm_id", "source_key", name="uq_alerts_source"),
    )
    op.create_index("ix_alerts_farm_status", "alerts", ["farm_id", "status"])
    op.create_table(
        "escalation_contacts",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("farm_id", sa.String(64), sa.ForeignKey("farms.id", ondelete="CASCADE"), nullable=False),
        sa.Column("position", sa.Integer, nullable=False),
        sa.Column("name", sa.Text, nullable=False),
        sa.Column("channel", sa.String(16), nullable=False),
        sa.Column("address", sa.Text, nullable=False),
        sa.Column("after_min", sa.Float, nullable=False, server_default="30"),
        sa.UniqueConstraint("farm_id", "position", name="uq_escalation_position"),
    )
    op.create_table(
        "plans",
        sa.Column("id", sa.String(64), primary_key=True),
        sa.Column("farm_id", sa.String(64), sa.ForeignKey("farms.id", ondelete="CASCADE"), nullable=False),
        sa.Column("submitted_by", sa.Integer, sa.ForeignKey("users.id", ondelete="SET NULL"), nullable=True),
        sa.Column("submitted_at", F, nullable=False),
        sa.Column("t_start", F, nullable=False),
        sa.Column("step_s", sa.Float, nullable=False),
        sa.Column("setpoints_json", sa.Text, nullable=False),
        sa.Column("override", sa.Boolean, nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("reason", sa.Text, nullable=False, server_default=""),
        sa.Column("edge_t", F, nullable=True),
    )
    op.create_index("ix_plans_farm", "plans", ["farm_id", "submitted_at"])
    op.create_table(
        "reports",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("farm_id", sa.String(64), sa.ForeignKey("farms.id", ondelete="CASCADE"), nullable=False),
        sa.Column("flock_id", sa.Integer, sa.ForeignKey("flocks.id", ondelete="SET NULL"), nullable=True),
        sa.Column("kind", sa.String(32), nullable=False),
        sa.Column("status", sa.String(16), nullable=False),
        sa.Column("created_by", sa.Integer, sa.ForeignKey("users.id", ondelete="SET NULL"), nullable=True),
        sa.Column("created_at", F, nullable=False),
        sa.Column("params_json", sa.Text, nullable=False, server_default="{}"),
        sa.Column("content_type", sa.String(64), nullable=True),
        sa.Column("content", sa.LargeBinary, nullable=True),
        sa.Column("sha256", sa.String(64), nullable=True),
    )
    op.create_index("ix_reports_farm", "reports", ["farm_id"])
    op.create_table(
        "audit",
        sa.Column("id", sa.Integer, primary_key=True, autoincrement=True),
        sa.Column("at", F, nullable=False),
        sa.Column("user_id", sa.Integer, nullable=True),
        sa.Column("username", sa.String(64), nullable=False),
        sa.Column("action", sa.String(64), nullable=False),
        sa.Column("target", sa.Text, nullable=False, server_default=""),
        sa.Column("detail_json", sa.Text, nullable=False, server_default="{}"),
        sa.Column("remote", sa.String(64), nullable=False, server_default=""),
    )
    op.create_index("ix_audit_at", "audit", ["at"])


def downgrade() -> None:
    for name in (
        "audit",
        "reports",
        "plans",
        "escalation_contacts",
        "alerts",
        "flock_daily",
        "flocks",
        "farm_access",
        "houses",
        "farms",
        "tokens",
        "users",
        "watermarks",
        "records",
    ):
        op.drop_table(name)
