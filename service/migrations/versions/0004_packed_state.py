"""A filtered fix's filter state, packed: float64 bytes instead of JSON.

Every filtered fix keeps the filter's state after it (the smoother's and a
rerun's input): 89 floats for the two-model IMM, packed by TrackState.to_bytes
(it reloads exactly, and is a fraction of its JSON's size). Revision 0005
packs the JSON states this revision leaves beside it.

Revision ID: 0004
Revises: 0003
"""

import sqlalchemy as sa
from alembic import op

revision = "0004"
down_revision = "0003"
branch_labels = None
depends_on = None


def upgrade() -> None:
    with op.batch_alter_table("efiln_fixes") as table:
        table.add_column(sa.Column("packed_state", sa.LargeBinary, nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("efiln_fixes") as table:
        table.drop_column("packed_state")
