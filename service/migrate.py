"""The store's schema under Alembic: upgrade to the newest revision, under a lock.

`efiln db upgrade` runs it once per deployment; the service runs it at start
too (EFILN_MIGRATE_ON_START), so a single machine needs no extra step. Either
way the migration holds a lock (PostgreSQL: an advisory lock; SQLite: the
write lock, BEGIN IMMEDIATE on the store's engine), so replicas starting
together migrate once.

A database written before migrations existed holds the first revision's
tables but no alembic_version: it is stamped at that revision, then
upgraded, with its rows as they were.

A store already at this code's newest revision (every start but the first)
is told so by one read of alembic_version, without loading Alembic, whose
import costs a process a fifth of a second of its start; Alembic is loaded
only to migrate, or to name the head of the migrations folder.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from sqlalchemy import inspect
from sqlalchemy.engine import Connection, Engine

if TYPE_CHECKING:
    from alembic.config import Config

MIGRATIONS = Path(__file__).with_name("migrations")
FIRST = "0001"
HEAD = "0006"  # the newest revision in MIGRATIONS (a test holds the two together): what a start checks for
LOCK_KEY = 0x4546494C4E  # "EFILN": the advisory lock every replica's migration takes


def _config(connection: Connection) -> Config:
    from alembic.config import Config

    config = Config()
    config.set_main_option("script_location", str(MIGRATIONS))
    config.attributes["connection"] = connection
    return config


def head() -> str:
    """The newest revision in the migrations folder, as Alembic reads it."""
    from alembic.script import ScriptDirectory

    revision = ScriptDirectory(str(MIGRATIONS)).get_current_head()
    assert revision is not None, "the migrations folder has no revision"
    return revision


def current(connection: Connection) -> str | None:
    """The revision the database is at (None: never migrated), as Alembic reads it."""
    from alembic.runtime.migration import MigrationContext

    return MigrationContext.configure(connection).get_current_revision()


def stored(connection: Connection) -> str | None:
    """The revision alembic_version holds, read without Alembic (None: no table, or no row). The
    revisions are one line, so the table holds one row."""
    if not inspect(connection).has_table("alembic_version"):
        return None
    return connection.exec_driver_sql("SELECT version_num FROM alembic_version").scalar()


def upgrade(engine: Engine, revision: str = "head") -> str:
    """Bring the database to `revision` under the migration lock; returns the revision it is at."""
    if revision in ("head", HEAD):
        with engine.connect() as connection:
            if stored(connection) == HEAD:  # nothing to do: no lock, no Alembic (another replica's is done)
                return HEAD
    from alembic import command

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
