"""Alembic's environment for the store: run by efiln.service.migrate, never by hand-edited ini files.

The connection comes in through `config.attributes["connection"]` (already
holding the migration lock), so the service, `efiln db upgrade` and the tests
all migrate the same way.
"""

from alembic import context

from efiln.service.store import metadata

connection = context.config.attributes["connection"]
context.configure(connection=connection, target_metadata=metadata, render_as_batch=connection.dialect.name == "sqlite")
with context.begin_transaction():
    context.run_migrations()
