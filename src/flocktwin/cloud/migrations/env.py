"""Alembic environment of the cloud store: run with the engine the service passes in
``config.attributes["engine"]`` (``flocktwin.cloud.db.upgrade``); no alembic.ini."""

from __future__ import annotations

from alembic import context

from flocktwin.cloud.db import metadata

engine = context.config.attributes["engine"]
with engine.begin() as connection:
    context.configure(
        connection=connection,
        target_metadata=metadata,
        render_as_batch=connection.dialect.name == "sqlite",  # ALTER TABLE on SQLite
        compare_type=True,
    )
    with context.begin_transaction():
        context.run_migrations()
