"""The store's schema under Alembic: upgrade to the newest revision, under a lock.

`efiln db upgrade` runs it once per deployment; the service runs it at start
too (EFILN_MIGRATE_ON_START), so a single machine needs no extra step. Either
way the migration holds a lock (PostgreSQL: an advisory lock; SQLite: the
write lock, BEGIN IMMEDIATE on the store's engine), so replicas starting
together migrate once.

A database written before migrations existed holds the first revision's
tables but no alembic_version: it is stamped at that revision, then
upgraded, with its rows as they were.
"""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import inspect
from sqlalchemy.engine import Connection, Engine

MIGRATIONS = Path(__file__).with_name("migrations")
FIRST = "0001"
LOCK_KEY = 0x4546494C4E  # "EFILN": the advisory lock every replica's migration takes


def _config(connection: Connection) -> Config:
    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS))
    config.attributes["connection"] = connection
    return config


def head() -> str:
    """The newest revision this code knows."""
    revision = ScriptDirectory(str(MIGRATIONS)).get_current_head()
    assert revision is not None, "the migrations folder has no revision"
    return revision


def current(connection: Connection) -> str | None:
    """The revision the database is at (None: never migrated)."""
    return MigrationContext.configure(connection).get_current_revision()


def upgrade(engine: Engine, revision: str = "head") -> str:
    """Bring the database to `revision` under the migration lock; returns the revision it is at."""
    with engine.connect() as connection:
        postgres = connection.dialect.name == "postgresql"
        if postgres:
            connection.exec_driver_sql(f"SELECT pg_advisory_lock({LOCK_KEY})")
            connection.commit()
        try:
            # On the store's SQLite engine a write transaction begins with BEGIN IMMEDIATE (efiln.service.store).
            with connection.execution_options(write=True).begin():
                config = _config(connection)
                if current(connection) is None and inspect(connection).has_table("efiln_targets"):
                    command.stamp(config, FIRST)  # written before migrations: its tables are the first revision
                command.upgrade(config, revision)
            return current(connection) or ""
        finally:
            if postgres:
                connection.exec_driver_sql(f"SELECT pg_advisory_unlock({LOCK_KEY})")
                connection.commit()
