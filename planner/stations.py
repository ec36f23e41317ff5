"""What a registered station is: one enum for the registry, the wire contract and the
service (docs/architecture.md, "Arrows", says why it lives here)."""

from enum import StrEnum


class StationType(StrEnum):
    CAV = "CAV"
    HDV = "HDV"
    OBSTACLE = "obstacle"  # the slow vehicle U (``planner.vehicles.VehicleKind``)
    RSU = "RSU"  # a roadside unit: fixed, it relays reports and observes, never planned


OBSERVERS = (StationType.CAV, StationType.RSU)
"""The station types whose observations of others the SP weighs (and that belong to a
fleet)."""
