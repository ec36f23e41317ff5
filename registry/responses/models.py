"""The learned models of the drivers, and the evidence each maneuver added."""

from __future__ import annotations

from sqlalchemy import BigInteger, Boolean, Index, String, Text
from sqlalchemy.orm import Mapped, mapped_column

from db.base import Base
from db.ids import ID_LENGTH


class DriverModelRow(Base):
    __tablename__ = "sp_driver_models"

    vehicle_id: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)
    model_json: Mapped[str] = mapped_column(Text)
    """The prior it started from, the posterior and its counts (``planner.response``'s
    ``ResponseModel.as_dict``)."""
    stubborn: Mapped[bool] = mapped_column(Boolean)
    maneuvers: Mapped[int] = mapped_column(BigInteger)
    updated_at_us: Mapped[int] = mapped_column(BigInteger)
    version: Mapped[int] = mapped_column(BigInteger)
    """Moved by one at every update (one maneuver's evidence)."""


class DriverEvidenceRow(Base):
    """One maneuver's evidence on one driver: recorded once (a replica that takes a
    maneuver over and ends it again adds nothing)."""

    __tablename__ = "sp_driver_evidence"

    vehicle_id: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)
    maneuver_id: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)
    seq: Mapped[int] = mapped_column(BigInteger)
    """The driver's model's version after this evidence (1 for its first maneuver)."""
    evidence_json: Mapped[str] = mapped_column(Text)
    """Per tick: C(k), c_i(k) in force and M_i(k) measured; and what the model predicted."""
    stubborn_after: Mapped[bool] = mapped_column(Boolean)
    recorded_at_us: Mapped[int] = mapped_column(BigInteger)

    __table_args__ = (Index("ix_sp_driver_evidence_vehicle_seq", "vehicle_id", "seq"),)
