"""The SP's own ticks of its wall maneuvers, one instant at a time: the ticks due at t_k
(one wake-up's share of this replica) are one batch, an ``Instant``.

An instant is read in one read (the maneuvers this process did not store last in one
query, and the reports around all of them in one: on PostgreSQL one statement), each of
its ticks decided on its own (the CPU part, in the clock's worker threads), and all of
them saved in one write with their assessments (on PostgreSQL one statement and one
ledger call, ``registry.maneuvers.statement``). Each tick is whole or absent on its own:
one whose maneuver another process moved on is decided again alone, from a fresh read,
and does not hold back the others. A tick on the clock of one maneuver (t_0 in its
request) is an instant of one: there is no other path. The instant is where a
computation shared by every maneuver at t_k goes, between their reads and their saves.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

from app.errors import Conflict
from app.sp.regional import Closing, Opening, with_region_cost
from ledger.errors import ConflictingUpdate, NotFound
from planner.record import TickRecord
from registry import Around, ManeuverRecord, StateReport

if TYPE_CHECKING:
    from app.sp.maneuvers import Maneuvers, Planned

MAX_TICK_ATTEMPTS = 3
"""How often a wall tick is decided again after another SP process stored the same
maneuver's tick first (each attempt replays what that process stored)."""


@dataclass(frozen=True)
class Scheduled:
    maneuver_id: str
    next_k: int
    start_s: float
    delta_s: float


@dataclass(frozen=True)
class Lost:
    """A wall tick that found participants silent past the bound: the maneuver ended."""

    vehicles: list[str]


Outcome = TickRecord | Lost | Exception
"""What became of one tick of an instant: its record (stored now, or replayed), the
maneuver lost, or the failure that left it for the next wake-up."""


@dataclass
class Entry:
    """One maneuver's tick in an instant, as it goes: read, planned, then its outcome."""

    maneuver_id: str
    maneuver: ManeuverRecord | None = None
    read: Around | None = None
    planned: Planned | None = None
    outcome: Outcome | None = None


class Instant:
    """The wall ticks due at one instant t_k: read (``WallTicks.open``), each planned
    (``plan``, in any thread, each entry once), then saved together (``close``)."""

    def __init__(
        self,
        ticks: WallTicks,
        time_s: float,
        started: float,
        entries: list[Entry],
        regions: dict[str, Opening] | None = None,
    ):
        self.ticks, self.time_s, self.started, self.entries = ticks, time_s, started, entries
        self.regions = regions or {}
        """The regions of the instant's maneuvers as t_k found them (``app.sp.regional``)."""

    def planning(self) -> list[Entry]:
        """The entries to plan (the others are replayed, lost or failed already)."""
        return [e for e in self.entries if e.outcome is None]

    def to_save(self) -> list[Entry]:
        """The entries planned and not failed: what the instant's regions move by and its
        write carries."""
        return [e for e in self.entries if e.planned is not None and e.outcome is None]

    def plan(self, entry: Entry) -> None:
        """Decide one tick (nothing written); a failure is its outcome."""
        assert entry.maneuver is not None and entry.read is not None
        try:
            entry.planned = self.ticks.maneuvers.plan_tick(
                entry.maneuver,
                self.time_s,
                wait=False,
                read=entry.read,
                region=self.regions.get(entry.maneuver.region_id),
            )
        except Exception as exc:  # noqa: BLE001 - this tick fails, not the instant's others
            entry.outcome = exc

    def close(self, again: bool = True) -> dict[str, Outcome]:
        """Save every tick planned in one write and tell of each; ``again``: a tick whose
        maneuver moved on meanwhile is decided again alone (else its outcome is the
        ``ConflictingUpdate``), and an instant whose regions' rows were refused whole
        (another process appended to a region meanwhile) is decided again whole, once,
        from fresh reads, so that its maneuvers still meet. Each maneuver's outcome, by
        id."""
        closing = self._close_regions()
        self.ticks.save(self, closing)
        refused = [e for e in self.entries if isinstance(e.outcome, ConflictingUpdate)]
        if again and closing is not None and closing.rows and len(refused) > 1:
            ids = {e.maneuver_id for e in refused}
            if all(e.planned is None or e.maneuver_id in ids for e in self.entries):
                self._again_whole(refused)
        for entry in self.entries:
            if again and isinstance(entry.outcome, ConflictingUpdate):
                entry.outcome = self.ticks.again(entry.maneuver_id, self.time_s, self.started)
        found: dict[str, Outcome] = {}
        for entry in self.entries:
            assert entry.outcome is not None, "every tick planned is saved or failed"
            found[entry.maneuver_id] = entry.outcome
        return found

    def _again_whole(self, refused: list[Entry]) -> None:
        """The refused ticks as an instant of their own, read afresh (its own refusals
        are then decided again alone)."""
        retry = self.ticks.open(self.time_s, [e.maneuver_id for e in refused], self.started)
        for entry in retry.planning():
            retry.plan(entry)
        outcomes = retry.close(again=False)
        for entry in refused:
            entry.outcome = outcomes[entry.maneuver_id]

    def _close_regions(self) -> Closing | None:
        """Each region measured in at t_k moved once by every tick planned (eq. 1 over
        all of them), each record given its region's C(k+1): the rows, as the part the
        instant's save carries (None: no maneuver here reads a region)."""
        planned = self.to_save()
        if not self.regions or not planned:
            return None
        ticks = [(_planned(e).maneuver, _planned(e).measured) for e in planned]
        regional = self.ticks.maneuvers.regional
        closing = regional.close(ticks, self.regions, self.time_s)
        after, late = closing.after, closing.late
        for entry in planned:
            one = _planned(entry)
            region = one.maneuver.region_id
            if one.region is None or region not in after:
                continue
            notes = [one.region.note()] if region in late and not one.region.late else []
            one.process.compliance.impose_global_cost(after[region])
            entry.planned = replace(one, record=with_region_cost(one.record, after[region], notes))
        return closing


class WallTicks:
    """The wall maneuvers' ticks of one SP process (``Maneuvers.wall``)."""

    def __init__(self, maneuvers: Maneuvers) -> None:
        self.maneuvers = maneuvers

    def scheduled(self) -> list[Scheduled]:
        """The wall maneuvers under way, with t_0, Delta and the k of their next tick."""
        setup = self.maneuvers.parameters.setup
        return [
            Scheduled(m.maneuver_id, m.next_k, m.start_s, setup(m.config).sampling_period_s)
            for m in self.maneuvers.registry.maneuvers.on_clock()
        ]

    def tick(self, maneuver_id: str, time_s: float, started: float) -> TickRecord | Lost:
        """One maneuver's tick at t_k, an instant of one: late reports are predicted (and
        the tick says so); a participant silent past the bound is lost and the maneuver
        ends (``Lost``). Idempotent per t_k like a stepped tick."""
        for _ in range(MAX_TICK_ATTEMPTS):
            instant = self.open(time_s, [maneuver_id], started)
            for entry in instant.planning():
                instant.plan(entry)
            outcome = instant.close(again=False)[maneuver_id]
            if isinstance(outcome, ConflictingUpdate):
                continue  # another process ticked meanwhile: replay what it stored
            if isinstance(outcome, Exception):
                raise outcome
            return outcome
        raise Conflict(f"maneuver {maneuver_id!r} is being ticked elsewhere")

    def again(self, maneuver_id: str, time_s: float, started: float) -> Outcome:
        """A tick of an instant whose maneuver moved on, decided again alone."""
        try:
            return self.tick(maneuver_id, time_s, started)
        except Exception as exc:  # noqa: BLE001 - its outcome: the next wake-up tries again
            return exc

    def open(self, time_s: float, maneuver_ids: Sequence[str], started: float) -> Instant:
        """The instant's reads: each maneuver as this process stored it last (when its
        next tick is this one), the others in one read; ticks stored already replayed;
        the reports around all of them in one read; the lost ones ended."""
        entries = [Entry(m) for m in dict.fromkeys(maneuver_ids)]
        self._records(entries, time_s)
        reading = [e for e in entries if e.outcome is None]
        queries = [self.maneuvers.near(_maneuver(e), time_s) for e in reading]
        reads = self.maneuvers.registry.reports.around_many(queries)
        for entry, read in zip(reading, reads, strict=True):
            entry.read = read
            self._lose(entry, time_s)
        return Instant(self, time_s, started, entries, self._regions(entries, time_s))

    def _regions(self, entries: list[Entry], time_s: float) -> dict[str, Opening]:
        """The regions of the maneuvers to tick that read their region's C, in one read."""
        ticking = [_maneuver(e) for e in entries if e.outcome is None and _maneuver(e).region_cost]
        if not ticking:
            return {}
        first = ticking[0]
        return self.maneuvers.regional.open(
            [m.region_id for m in ticking], time_s, first.config, first.maneuver_id, held=True
        )

    def _records(self, entries: list[Entry], time_s: float) -> None:
        """Each entry's maneuver (held, or read with the others in one read), or its
        outcome: the tick replayed, or why it cannot be ticked."""
        held = self.maneuvers.held
        for entry in entries:
            kept = held.pop(entry.maneuver_id, None)
            if kept is not None and self._next_is_at(kept, time_s):
                entry.maneuver = kept  # (else ticked elsewhere since: read it again)
        unread = [e.maneuver_id for e in entries if e.maneuver is None]
        found = self.maneuvers.registry.maneuvers.many(unread) if unread else {}
        for entry in entries:
            entry.maneuver = entry.maneuver or found.get(entry.maneuver_id)
            if entry.maneuver is None:
                entry.outcome = NotFound(f"unknown maneuver {entry.maneuver_id!r}")
                continue
            try:
                entry.outcome = self.maneuvers.replayed(entry.maneuver, time_s)
            except Exception as exc:  # noqa: BLE001 - ended, or not its next tick
                entry.outcome = exc

    def _lose(self, entry: Entry, time_s: float) -> None:
        """End the maneuver when a participant is lost (its outcome ``Lost``)."""
        assert entry.maneuver is not None and entry.read is not None
        lost = self._lost(entry.maneuver, time_s, entry.read.latest)
        if not lost:
            return
        try:
            self.maneuvers.end(
                entry.maneuver,
                f"lost: no report from {', '.join(lost)} "
                f"for over {self._lost_after_s(entry.maneuver):g} s",
            )
            entry.outcome = Lost(lost)
        except Exception as exc:  # noqa: BLE001 - moved on meanwhile: decided again
            entry.outcome = exc

    def save(self, instant: Instant, closing: Closing | None = None) -> None:
        """Every tick planned saved in one write (``registry``'s ``save_ticks``, carrying
        ``closing``: the regions' rows), each whole or absent, then told
        (``Maneuvers.after_save``); each entry's outcome."""
        planned = instant.to_save()
        saves = [self.maneuvers.tick_save(_planned(e)) for e in planned]
        try:
            found = self.maneuvers.registry.maneuvers.save_ticks
            results = found(saves, None if closing is None else closing.part) if saves else []
        except Exception as exc:  # noqa: BLE001 - the write failed whole: every tick of it
            for entry in planned:
                entry.outcome = exc
            if closing is not None:
                self.maneuvers.regional.saved(closing, stored=False)
            return
        if closing is not None:
            stored = any(not isinstance(saved, Exception) for saved in results)
            self.maneuvers.regional.saved(closing, stored)
        for entry, saved in zip(planned, results, strict=True):
            if isinstance(saved, Exception):
                entry.outcome = saved
                continue
            try:
                entry.outcome = self.maneuvers.after_save(_planned(entry), saved, instant.started)
            except Exception as exc:  # noqa: BLE001 - stored: a replay at the next wake-up
                entry.outcome = exc

    def _next_is_at(self, maneuver: ManeuverRecord, time_s: float) -> bool:
        """Whether the maneuver's next tick, as this record has it, is the one at t_k."""
        delta_s = self.maneuvers.parameters.setup(maneuver.config).sampling_period_s
        start_s = float(maneuver.snapshot["start_s"])
        return abs(start_s + maneuver.next_k * delta_s - time_s) < delta_s / 2

    def _lost_after_s(self, maneuver: ManeuverRecord) -> float:
        delta = self.maneuvers.parameters.setup(maneuver.config).sampling_period_s
        return self.maneuvers.settings.lost_after_periods * delta

    def _lost(
        self, maneuver: ManeuverRecord, time_s: float, latest: dict[str, StateReport]
    ) -> list[str]:
        """The participants not heard from within the bound before t_k (by their stored
        reports, or by ones this process received and could not store in time), while
        this process was listening (the bound counts from where it stopped, if earlier)."""
        heard = self.maneuvers.heard
        oldest = min(time_s, self.maneuvers.listened()) - self._lost_after_s(maneuver)

        def last_s(v: str) -> float:
            stored = latest[v].generation_time_s if v in latest else -math.inf
            return max(stored, min(heard.get(v, -math.inf), time_s))

        return [v for v in maneuver.participants if last_s(v) < oldest]


def _maneuver(entry: Entry) -> ManeuverRecord:
    assert entry.maneuver is not None, "an entry read has its maneuver"
    return entry.maneuver


def _planned(entry: Entry) -> Planned:
    assert entry.planned is not None, "an entry saved was planned"
    return entry.planned
