"""Each vehicle's latest state report, its reports of the last few seconds, and what the
CAVs observe of their neighbours."""

from __future__ import annotations

from sqlalchemy import BigInteger, Double, ForeignKey, Index, String
from sqlalchemy.orm import Mapped, mapped_column

from db.base import Base
from db.ids import ID_LENGTH

REPORTS_FILLFACTOR = 70
"""Percent of a page of ``sp_reports`` filled by inserts: the rest takes the next versions
of its rows (a HOT update needs room on the same page)."""


class ReportRow(Base):
    """A vehicle's latest report, replaced ten times a second. No column of it is indexed
    but the key, and its pages keep room (``fillfactor`` 70 on PostgreSQL), so that a
    replacement is a HOT update: no new index entry, and the old version is reclaimed
    from the page without a vacuum (migration 0015)."""

    __tablename__ = "sp_reports"
    __table_args__ = {"postgresql_with": {"fillfactor": REPORTS_FILLFACTOR}}

    vehicle_id: Mapped[str] = mapped_column(
        String(ID_LENGTH), ForeignKey("sp_vehicles.vehicle_id"), primary_key=True
    )
    generation_time_s: Mapped[float] = mapped_column(Double)
    x_m: Mapped[float] = mapped_column(Double)
    y_m: Mapped[float] = mapped_column(Double)
    heading_rad: Mapped[float] = mapped_column(Double)
    speed_mps: Mapped[float] = mapped_column(Double)
    accel_mps2: Mapped[float] = mapped_column(Double)
    received_at_us: Mapped[int] = mapped_column(BigInteger)
    """Not indexed: only a vehicle's first report asks for the road's clock, which reads
    every row (an index would make each replacement a new index entry)."""
    history_at_s: Mapped[float | None] = mapped_column(Double)
    """The generation time of the vehicle's newest history row."""


class ReportHistoryRow(Base):
    __tablename__ = "sp_report_history"

    vehicle_id: Mapped[str] = mapped_column(
        String(ID_LENGTH), ForeignKey("sp_vehicles.vehicle_id"), primary_key=True
    )
    generation_time_s: Mapped[float] = mapped_column(Double, primary_key=True)
    x_m: Mapped[float] = mapped_column(Double)
    y_m: Mapped[float] = mapped_column(Double)
    heading_rad: Mapped[float] = mapped_column(Double)
    speed_mps: Mapped[float] = mapped_column(Double)
    accel_mps2: Mapped[float] = mapped_column(Double)


class ObservationRow(Base):
    __tablename__ = "sp_observations"

    observer_id: Mapped[str] = mapped_column(
        String(ID_LENGTH), ForeignKey("sp_vehicles.vehicle_id"), primary_key=True
    )
    observed_id: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)
    generation_time_s: Mapped[float] = mapped_column(Double, primary_key=True)
    x_m: Mapped[float] = mapped_column(Double)
    y_m: Mapped[float] = mapped_column(Double)
    speed_mps: Mapped[float] = mapped_column(Double)
    sigma_position_m: Mapped[float] = mapped_column(Double)
    sigma_speed_mps: Mapped[float] = mapped_column(Double)

    __table_args__ = (
        Index("ix_sp_observations_observed_time", "observed_id", "generation_time_s"),
    )
