"""Each region's C(k) history (append-only, one row per closed instant) and the stepped
ticks' measurements an instant of their region is closed from."""

from __future__ import annotations

from sqlalchemy import BigInteger, Double, Integer, String, Text, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from db.base import Base
from db.ids import ID_LENGTH


class RegionCostRow(Base):
    """One closed instant t_k of a region: C(k) in force, C(k+1) after it, and the agents
    whose M_j(k) moved it. The key (region, instant) lets one SP process only close an
    instant; ``seq`` counts the region's rows (unique too: two closers of the next row
    cannot both append it)."""

    __tablename__ = "sp_region_costs"
    __table_args__ = (UniqueConstraint("region_id", "seq"),)

    region_id: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)
    instant_us: Mapped[int] = mapped_column(BigInteger, primary_key=True)
    """t_k in microseconds of the maneuvers' clock."""
    seq: Mapped[int] = mapped_column(Integer)
    time_s: Mapped[float] = mapped_column(Double)
    cost_before: Mapped[float] = mapped_column(Double)
    """C(k), in force at t_k."""
    cost_after: Mapped[float] = mapped_column(Double)
    """C(k+1) = C(k) + alpha (Q* - mean M_j(k)) (eq. 1)."""
    movers_json: Mapped[str] = mapped_column(Text)
    """The agents that moved it: [[agent, maneuver, M_j(k)], ...]."""
    closed_by: Mapped[str] = mapped_column(String(ID_LENGTH))
    """The maneuver whose tick closed the instant."""
    created_at_us: Mapped[int] = mapped_column(BigInteger)


class RegionMeasureRow(Base):
    """What a stepped tick measured at t_k in a region (the agents eq. 1 averages, with
    their M), kept until the region's first tick at a later instant closes t_k from every
    such row."""

    __tablename__ = "sp_region_measures"

    region_id: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)
    instant_us: Mapped[int] = mapped_column(BigInteger, primary_key=True)
    maneuver_id: Mapped[str] = mapped_column(String(ID_LENGTH), primary_key=True)
    time_s: Mapped[float] = mapped_column(Double)
    measured_json: Mapped[str] = mapped_column(Text)
    """[[agent, M_j(k)], ...] in the order measured."""
    created_at_us: Mapped[int] = mapped_column(BigInteger)
