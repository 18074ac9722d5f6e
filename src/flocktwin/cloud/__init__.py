"""Layer 5, the cloud: record store (SQLite default, PostgreSQL)."""
