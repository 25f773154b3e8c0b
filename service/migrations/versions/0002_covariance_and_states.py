"""Per-fix covariance, mode probability, filter state and reading.

Filtered fixes carry their 3x3 covariance and the manoeuvre model's
probability, and each keeps the filter's state after it, which the smoother
and a rerun for an out-of-order reading start from; raw fixes keep the
covariance the filter was fed and the reading (a rerun's residuals). Added
nullable; revision 0005 fills them in where this revision leaves them empty.

Revision ID: 0002
Revises: 0001
"""

import sqlalchemy as sa
from alembic import op

revision = "0002"
down_revision = "0001"
branch_labels = None
depends_on = None

FLOAT = sa.Float(53)
COLUMNS = (
    ("cov", sa.Text),
    ("mode_probability", FLOAT),
    ("state", sa.Text),
    ("ex", FLOAT),
    ("ey", FLOAT),
    ("ez", FLOAT),
)


def upgrade() -> None:
    # batch_alter_table: SQLite adds the columns in place (ALTER TABLE ... ADD COLUMN), nothing copied.
    with op.batch_alter_table("efiln_fixes") as table:
        for name, kind in COLUMNS:
            table.add_column(sa.Column(name, kind, nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("efiln_fixes") as table:
        for name, _ in reversed(COLUMNS):
            table.drop_column(name)
