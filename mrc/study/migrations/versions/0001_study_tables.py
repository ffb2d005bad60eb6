"""The study tables: study, method, case, rendition, reader, assignment, label, grade,
frame_flag.

Revision ID: 0001
Revises: (none)
Create Date: 2026-12-24
"""

from __future__ import annotations

import sqlalchemy as sa
from alembic import op

revision = "0001"
down_revision = None
branch_labels = None
depends_on = None


def upgrade() -> None:
    """Apply this revision."""
    op.create_table("study",
    sa.Column("id", sa.Integer(), nullable=False),
    sa.Column("name", sa.String(length=200), nullable=False),
    sa.Column("created_utc", sa.DateTime(timezone=True), nullable=False),
    sa.Column("seed", sa.Integer(), nullable=False),
    sa.Column("side_by_side", sa.Boolean(), nullable=False),
    sa.Column("repeat_fraction", sa.Float(), nullable=False),
    sa.Column("description", sa.Text(), nullable=False),
    sa.PrimaryKeyConstraint("id"),
    sa.UniqueConstraint("name")
    )
    op.create_table("case",
    sa.Column("id", sa.Integer(), nullable=False),
    sa.Column("study_id", sa.Integer(), nullable=False),
    sa.Column("name", sa.String(length=200), nullable=False),
    sa.Column("source", sa.Text(), nullable=False),
    sa.Column("pixel_mm", sa.Float(), nullable=True),
    sa.Column("n_frames", sa.Integer(), nullable=True),
    sa.Column("origin", sa.String(length=20), nullable=False),
    sa.Column("added_utc", sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(["study_id"], ["study.id"], ondelete="CASCADE"),
    sa.PrimaryKeyConstraint("id"),
    sa.UniqueConstraint("study_id", "name", name="uq_case_name")
    )
    op.create_table("method",
    sa.Column("id", sa.Integer(), nullable=False),
    sa.Column("study_id", sa.Integer(), nullable=False),
    sa.Column("name", sa.String(length=100), nullable=False),
    sa.ForeignKeyConstraint(["study_id"], ["study.id"], ondelete="CASCADE"),
    sa.PrimaryKeyConstraint("id"),
    sa.UniqueConstraint("study_id", "name", name="uq_method_name")
    )
    op.create_table("reader",
    sa.Column("id", sa.Integer(), nullable=False),
    sa.Column("study_id", sa.Integer(), nullable=False),
    sa.Column("name", sa.String(length=100), nullable=False),
    sa.Column("seed", sa.Integer(), nullable=False),
    sa.Column("added_utc", sa.DateTime(timezone=True), nullable=False),
    sa.ForeignKeyConstraint(["study_id"], ["study.id"], ondelete="CASCADE"),
    sa.PrimaryKeyConstraint("id"),
    sa.UniqueConstraint("study_id", "name", name="uq_reader_name")
    )
    op.create_table("assignment",
    sa.Column("id", sa.Integer(), nullable=False),
    sa.Column("reader_id", sa.Integer(), nullable=False),
    sa.Column("case_id", sa.Integer(), nullable=False),
    sa.Column("position", sa.Integer(), nullable=False),
    sa.Column("repeat_of", sa.Integer(), nullable=True),
    sa.Column("imported", sa.Boolean(), nullable=False),
    sa.ForeignKeyConstraint(["case_id"], ["case.id"], ondelete="CASCADE"),
    sa.ForeignKeyConstraint(["reader_id"], ["reader.id"], ondelete="CASCADE"),
    sa.ForeignKeyConstraint(["repeat_of"], ["assignment.id"], ondelete="CASCADE"),
    sa.PrimaryKeyConstraint("id"),
    sa.UniqueConstraint("reader_id", "position", name="uq_assignment_position")
    )
    op.create_table("rendition",
    sa.Column("id", sa.Integer(), nullable=False),
    sa.Column("case_id", sa.Integer(), nullable=False),
    sa.Column("method_id", sa.Integer(), nullable=False),
    sa.Column("run_file", sa.Text(), nullable=False),
    sa.Column("status", sa.String(length=20), nullable=False),
    sa.Column("error", sa.Text(), nullable=False),
    sa.ForeignKeyConstraint(["case_id"], ["case.id"], ondelete="CASCADE"),
    sa.ForeignKeyConstraint(["method_id"], ["method.id"], ondelete="CASCADE"),
    sa.PrimaryKeyConstraint("id"),
    sa.UniqueConstraint("case_id", "method_id", name="uq_rendition")
    )
    op.create_table("label",
    sa.Column("id", sa.Integer(), nullable=False),
    sa.Column("assignment_id", sa.Integer(), nullable=False),
    sa.Column("method_id", sa.Integer(), nullable=False),
    sa.Column("label", sa.String(length=4), nullable=False),
    sa.Column("panel", sa.Integer(), nullable=False),
    sa.ForeignKeyConstraint(["assignment_id"], ["assignment.id"], ondelete="CASCADE"),
    sa.ForeignKeyConstraint(["method_id"], ["method.id"], ondelete="CASCADE"),
    sa.PrimaryKeyConstraint("id"),
    sa.UniqueConstraint("assignment_id", "label", name="uq_label"),
    sa.UniqueConstraint("assignment_id", "method_id", name="uq_label_method")
    )
    op.create_table("grade",
    sa.Column("id", sa.Integer(), nullable=False),
    sa.Column("label_id", sa.Integer(), nullable=False),
    sa.Column("grade", sa.Float(), nullable=False),
    sa.Column("fit_for_use", sa.Boolean(), nullable=True),
    sa.Column("comment", sa.Text(), nullable=False),
    sa.Column("time_spent_s", sa.Float(), nullable=False),
    sa.Column("saved_utc", sa.DateTime(timezone=True), nullable=False),
    sa.CheckConstraint("grade >= 0 AND grade <= 5", name="ck_grade_scale"),
    sa.CheckConstraint("time_spent_s >= 0", name="ck_grade_time"),
    sa.ForeignKeyConstraint(["label_id"], ["label.id"], ondelete="CASCADE"),
    sa.PrimaryKeyConstraint("id"),
    sa.UniqueConstraint("label_id", name="uq_grade_label")
    )
    op.create_table("frame_flag",
    sa.Column("id", sa.Integer(), nullable=False),
    sa.Column("grade_id", sa.Integer(), nullable=False),
    sa.Column("frame", sa.Integer(), nullable=False),
    sa.ForeignKeyConstraint(["grade_id"], ["grade.id"], ondelete="CASCADE"),
    sa.PrimaryKeyConstraint("id"),
    sa.UniqueConstraint("grade_id", "frame", name="uq_frame_flag")
    )


def downgrade() -> None:
    """Undo this revision."""
    op.drop_table("frame_flag")
    op.drop_table("grade")
    op.drop_table("label")
    op.drop_table("rendition")
    op.drop_table("assignment")
    op.drop_table("reader")
    op.drop_table("method")
    op.drop_table("case")
    op.drop_table("study")
