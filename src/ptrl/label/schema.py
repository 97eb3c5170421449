"""The labelling database: projects, their queries, annotators, queue assignments and labels.

One row per (annotator, query) label is enforced by a unique constraint, so a retried request can
never store a label twice; `requests` remembers each client request id so a retry after a lost
acknowledgement is answered from the record instead of being applied again.
"""
from __future__ import annotations

import time

from sqlalchemy import (
    Boolean,
    Float,
    ForeignKey,
    Index,
    Integer,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

SCHEMA_VERSION = 1


def _now() -> float:
    return time.time()


class Base(DeclarativeBase):
    pass


class Meta(Base):
    """Key/value facts about the database itself (schema version)."""

    __tablename__ = "meta"
    key: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(Text)


class Project(Base):
    """A query set over one dataset, labelled for one task; identified by `key` (content hash)."""

    __tablename__ = "projects"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    key: Mapped[str] = mapped_column(String(64), unique=True)  # sha256 of fingerprint + starts + H
    task: Mapped[str] = mapped_column(String(64))
    dataset_fingerprint: Mapped[str | None] = mapped_column(String(128), nullable=True)
    dataset_path: Mapped[str | None] = mapped_column(Text, nullable=True)
    queries_path: Mapped[str | None] = mapped_column(Text, nullable=True)
    segment_length: Mapped[int] = mapped_column(Integer)
    num_queries: Mapped[int] = mapped_column(Integer)
    k: Mapped[int] = mapped_column(Integer, default=1)  # labels wanted per query
    instructions: Mapped[str] = mapped_column(Text)
    created_at: Mapped[float] = mapped_column(Float, default=_now)


class Query(Base):
    """One pair of segments; `idx` is its position in the project's QuerySet."""

    __tablename__ = "queries"
    __table_args__ = (UniqueConstraint("project_id", "idx", name="uq_query_project_idx"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(ForeignKey("projects.id", ondelete="CASCADE"), index=True)
    idx: Mapped[int] = mapped_column(Integer)
    start_0: Mapped[int] = mapped_column(Integer)
    start_1: Mapped[int] = mapped_column(Integer)


class Annotator(Base):
    """A person (or an admin). Only the sha256 of the token is stored."""

    __tablename__ = "annotators"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(100), unique=True)
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    is_admin: Mapped[bool] = mapped_column(Boolean, default=False)
    all_projects: Mapped[bool] = mapped_column(Boolean, default=True)  # else only `memberships`
    created_at: Mapped[float] = mapped_column(Float, default=_now)


class Membership(Base):
    """Projects an annotator created with `--project` may label."""

    __tablename__ = "memberships"
    annotator_id: Mapped[int] = mapped_column(ForeignKey("annotators.id", ondelete="CASCADE"), primary_key=True)
    project_id: Mapped[int] = mapped_column(ForeignKey("projects.id", ondelete="CASCADE"), primary_key=True)


class Assignment(Base):
    """A query placed in one annotator's queue (at most k annotators per query)."""

    __tablename__ = "assignments"
    __table_args__ = (UniqueConstraint("annotator_id", "query_id", name="uq_assignment"),)
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(ForeignKey("projects.id", ondelete="CASCADE"), index=True)
    annotator_id: Mapped[int] = mapped_column(ForeignKey("annotators.id", ondelete="CASCADE"), index=True)
    query_id: Mapped[int] = mapped_column(ForeignKey("queries.id", ondelete="CASCADE"), index=True)
    position: Mapped[float] = mapped_column(Float)  # queue order; undo moves a query to the front
    assigned_at: Mapped[float] = mapped_column(Float, default=_now)


class Label(Base):
    """One annotator's judgement of one query: value y in {0, 0.5, 1, -1 (skip)}, y=1: right better."""

    __tablename__ = "labels"
    __table_args__ = (
        UniqueConstraint("annotator_id", "query_id", name="uq_label_annotator_query"),
        Index("ix_labels_annotator_seq", "annotator_id", "seq"),
    )
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    project_id: Mapped[int] = mapped_column(ForeignKey("projects.id", ondelete="CASCADE"), index=True)
    annotator_id: Mapped[int] = mapped_column(ForeignKey("annotators.id", ondelete="CASCADE"))
    query_id: Mapped[int] = mapped_column(ForeignKey("queries.id", ondelete="CASCADE"), index=True)
    value: Mapped[float] = mapped_column(Float)
    seq: Mapped[int] = mapped_column(Integer)  # per-annotator write order; undo removes the largest
    created_at: Mapped[float] = mapped_column(Float, default=_now)


class LabelHistory(Base):
    """A label's earlier choice, kept when a new choice replaces it, so undo can restore it."""

    __tablename__ = "label_history"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    annotator_id: Mapped[int] = mapped_column(ForeignKey("annotators.id", ondelete="CASCADE"), index=True)
    query_id: Mapped[int] = mapped_column(ForeignKey("queries.id", ondelete="CASCADE"))
    value: Mapped[float] = mapped_column(Float)
    seq: Mapped[int] = mapped_column(Integer)
    created_at: Mapped[float] = mapped_column(Float)


class LoginLink(Base):
    """A one-time login code: usable once, until it expires; only its hash is stored."""

    __tablename__ = "login_links"
    code_hash: Mapped[str] = mapped_column(String(64), primary_key=True)
    annotator_id: Mapped[int] = mapped_column(ForeignKey("annotators.id", ondelete="CASCADE"), index=True)
    expires_at: Mapped[float] = mapped_column(Float)
    used_at: Mapped[float | None] = mapped_column(Float, nullable=True)


class BrowserSession(Base):
    """What a browser's login cookie holds: a session token (hashed here) that expires unless used."""

    __tablename__ = "sessions"
    token_hash: Mapped[str] = mapped_column(String(64), primary_key=True)
    annotator_id: Mapped[int] = mapped_column(ForeignKey("annotators.id", ondelete="CASCADE"), index=True)
    expires_at: Mapped[float] = mapped_column(Float)


class RequestRecord(Base):
    """A client request id already applied, with the answer it got (idempotent retries)."""

    __tablename__ = "requests"
    annotator_id: Mapped[int] = mapped_column(ForeignKey("annotators.id", ondelete="CASCADE"), primary_key=True)
    request_id: Mapped[str] = mapped_column(String(64), primary_key=True)
    kind: Mapped[str] = mapped_column(String(16))  # "label" | "undo"
    query_id: Mapped[int | None] = mapped_column(Integer, nullable=True)
    value: Mapped[float | None] = mapped_column(Float, nullable=True)
    created_at: Mapped[float] = mapped_column(Float, default=_now)
