"""Maneuvers (a lane change by one CAV) and their append-only ticks."""

from __future__ import annotations

from sqlalchemy import BigInteger, Boolean, Double, ForeignKey, Integer, String, Text
from sqlalchemy.orm import Mapped, mapped_column

from db.base import Base
from db.ids import ID_LENGTH


class ManeuverRow(Base):
    __tablename__ = "sp_maneuvers"

    maneuver_id: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)
    cav_id: Mapped[str] = mapped_column(String(ID_LENGTH), ForeignKey("sp_vehicles.vehicle_id"))
    obstacle_id: Mapped[str] = mapped_column(String(ID_LENGTH))
    period_id: Mapped[str | None] = mapped_column(String(ID_LENGTH), index=True)
    """The driving period the maneuver's drivers are assessed in (a period is a trip:
    many maneuvers run in one)."""
    participants_json: Mapped[str] = mapped_column(Text)
    config_json: Mapped[str] = mapped_column(Text)
    """The parameters in force when the maneuver started; it keeps them to the end."""
    phase: Mapped[str] = mapped_column(String(16))
    next_k: Mapped[int] = mapped_column(Integer)
    version: Mapped[int] = mapped_column(Integer)
    snapshot_json: Mapped[str] = mapped_column(Text)
    created_at_us: Mapped[int] = mapped_column(BigInteger)
    updated_at_us: Mapped[int] = mapped_column(BigInteger, index=True)
    ended_reason: Mapped[str | None] = mapped_column(String(200))
    """Why the maneuver ended early (abandoned, aborted by the operator), else None."""
    clock: Mapped[str] = mapped_column(String(8), server_default="stepped", default="stepped")
    """``stepped`` (its CAV asks for each t_k) or ``wall`` (the SP ticks it by itself)."""
    start_s: Mapped[float | None] = mapped_column(Double)
    """t_0 (the snapshot's), for the SP's clock to find what is due without reading it."""
    trips_json: Mapped[str | None] = mapped_column(Text)
    """Each measured human driver's own trip (the period it is assessed in), when the
    maneuver assesses its drivers in their own trips; None: in ``period_id`` (or none)."""
    region_id: Mapped[str] = mapped_column(
        String(ID_LENGTH), server_default="default", default="default", index=True
    )
    """The region of road C was in at t_0 (``planner.regions``): the maneuver keeps it to
    its end."""
    region_cost: Mapped[bool] = mapped_column(Boolean, server_default="0", default=False)
    """Whether its ticks read the region's C (else it keeps a C of its own: a maneuver in
    a period opened for its CAV, the paper's setting)."""


class ParticipantRow(Base):
    """Who takes part in which maneuver (a vehicle can list its maneuvers)."""

    __tablename__ = "sp_maneuver_participants"

    vehicle_id: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)
    maneuver_id: Mapped[str] = mapped_column(
        String(ID_LENGTH), ForeignKey("sp_maneuvers.maneuver_id"), primary_key=True
    )
    period_id: Mapped[str | None] = mapped_column(String(ID_LENGTH), index=True)
    """The driver's own trip the maneuver assesses it in (None: the maneuver's period)."""


class PeriodCavRow(Base):
    """The CAV a driving period is opened for: only it may run a maneuver in the period."""

    __tablename__ = "sp_period_cavs"

    period_id: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)
    cav_id: Mapped[str] = mapped_column(String(ID_LENGTH), ForeignKey("sp_vehicles.vehicle_id"))
    created_at_us: Mapped[int] = mapped_column(BigInteger)


class PeriodFleetRow(Base):
    """A fleet whose CAVs' maneuvers may assess a trip opened for no CAV (a trip without
    rows admits every fleet)."""

    __tablename__ = "sp_period_fleets"

    period_id: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)
    fleet: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)


class ManeuverTickRow(Base):
    __tablename__ = "sp_maneuver_ticks"

    maneuver_id: Mapped[str] = mapped_column(
        String(ID_LENGTH), ForeignKey("sp_maneuvers.maneuver_id"), primary_key=True
    )
    k: Mapped[int] = mapped_column(Integer, primary_key=True)
    time_s: Mapped[float] = mapped_column(Double)
    phase: Mapped[str] = mapped_column(String(16))
    lateral_go: Mapped[bool] = mapped_column(Boolean)
    record_json: Mapped[str] = mapped_column(Text)
    created_at_us: Mapped[int] = mapped_column(BigInteger)
