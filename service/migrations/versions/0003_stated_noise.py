"""A raw fix's stated noise and depth, so a rerun filters its reading as the first run did.

The tracking filter updates on each reading itself, with the noise model the
request stated (relative level, absolute floor) and the depth it measured; a
rerun for an out-of-order reading must feed it the same. Raw fixes keep them
here. Added nullable; revision 0005 fills in the stated noise of a raw fix
that has a reading and none stated.

Revision ID: 0003
Revises: 0002
"""

import sqlalchemy as sa
from alembic import op

revision = "0003"
down_revision = "0002"
branch_labels = None
depends_on = None

FLOAT = sa.Float(53)
COLUMNS = ("noise", "noise_floor", "depth", "depth_std")


def upgrade() -> None:
    with op.batch_alter_table("efiln_fixes") as table:
        for name in COLUMNS:
            table.add_column(sa.Column(name, FLOAT, nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("efiln_fixes") as table:
        for name in reversed(COLUMNS):
            table.drop_column(name)
