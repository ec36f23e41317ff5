"""Vehicles and their credentials: registration (the registry's record and the ledger's
wallet), rotation, and authentication with a short cache."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from app.security import digest, new_token
from ledger.errors import AlreadyExists
from ledger.service import Ledger
from registry import Registry, VehicleRecord

AUTH_CACHE_S = 2.0
"""How long a credential lookup is trusted: a credential rotated on another SP process
stops working here within that time."""
AUTH_CACHE_SIZE = 100_000


@dataclass(frozen=True)
class IssuedCredential:
    vehicle: VehicleRecord
    token: str
    """The bearer credential, shown once (the registry keeps its digest)."""


class Credentials:
    def __init__(self, ledger: Ledger, registry: Registry, clock: Callable[[], float]) -> None:
        self.ledger, self.registry, self.clock = ledger, registry, clock
        self._cache: dict[str, tuple[VehicleRecord | None, float]] = {}

    def _expiry_us(self, lifetime_s: float) -> int:
        return int((self.clock() + lifetime_s) * 1_000_000)

    def register(
        self,
        vehicle_id: str,
        station_type: str,
        desired_speed_mps: float | None,
        proclivity: float,
        lifetime_s: float,
    ) -> IssuedCredential:
        """A new vehicle, its credential and (but for the slow vehicle) its wallet.

        The wallet comes first: creating it again is no change, so a registration cut
        short between the two is completed by the next attempt (never a vehicle without
        its wallet)."""
        if station_type != "obstacle":
            self.ensure_wallet(vehicle_id, station_type)
        token = new_token()
        record = self.registry.vehicles.register(
            vehicle_id,
            station_type,
            digest(token),
            self._expiry_us(lifetime_s),
            desired_speed_mps,
            proclivity,
        )
        return IssuedCredential(record, token)

    def ensure_wallet(self, vehicle_id: str, station_type: str) -> None:
        try:
            self.ledger.create_wallet(vehicle_id, is_human=station_type == "HDV")
        except AlreadyExists:
            pass  # a wallet of the other kind: the registration decides (409 below)

    def rotate(self, vehicle_id: str, lifetime_s: float) -> IssuedCredential:
        """A new credential; the old one stops working (here at once)."""
        record = self.registry.vehicles.get(vehicle_id)
        token = new_token()
        expires = self._expiry_us(lifetime_s)
        self.registry.vehicles.set_credential(vehicle_id, digest(token), expires)
        self._cache.clear()
        return IssuedCredential(record, token)

    def update(
        self, vehicle_id: str, desired_speed_mps: float | None, proclivity: float
    ) -> VehicleRecord:
        """Change a vehicle's desired speed and the SP's prior q_i of its driver."""
        return self.registry.vehicles.update(vehicle_id, desired_speed_mps, proclivity)

    def reset_state(self, vehicle_id: str) -> int:
        """Forget the vehicle's reports and what was observed of it (an operator's repair
        of a poisoned state); rows removed."""
        self.registry.vehicles.get(vehicle_id)  # NotFound when unknown
        return self.registry.reports.reset(vehicle_id)

    def cached(self, token: str) -> tuple[bool, VehicleRecord | None]:
        """(True, what ``authenticate`` would answer) when the cache knows the credential,
        else (False, None); never touches the database."""
        found = self._cache.get(digest(token))
        if found is None or found[1] <= self.clock():
            return False, None
        return True, self._unexpired(found[0])

    def authenticate(self, token: str) -> VehicleRecord | None:
        """The vehicle whose unexpired credential this is (lookups cached ``AUTH_CACHE_S``)."""
        key = digest(token)
        now = self.clock()
        found = self._cache.get(key)
        if found is not None and found[1] > now:
            record = found[0]
        else:
            record = self.registry.vehicles.by_credential(key)
            if len(self._cache) >= AUTH_CACHE_SIZE:
                self._cache.clear()
            self._cache[key] = (record, now + AUTH_CACHE_S)
        return self._unexpired(record)

    def authenticate_many(self, tokens: list[str]) -> list[VehicleRecord | None]:
        """``authenticate`` of each token, with one database read for all the cache misses
        (the streams of a process re-check their credentials together)."""
        now = self.clock()
        keys = [digest(token) for token in tokens]
        missing = [k for k in keys if (f := self._cache.get(k)) is None or f[1] <= now]
        if missing:
            found = self.registry.vehicles.by_credentials(missing)
            if len(self._cache) + len(missing) >= AUTH_CACHE_SIZE:
                self._cache.clear()
            for key in missing:
                self._cache[key] = (found.get(key), now + AUTH_CACHE_S)
        return [self._unexpired(self._cache[k][0]) for k in keys]

    def _unexpired(self, record: VehicleRecord | None) -> VehicleRecord | None:
        if record is None or record.credential_expires_at_us < self.clock() * 1_000_000:
            return None
        return record
