-- The ticks of one instant in one call (migration 0019): the call that the save of an
-- instant's ticks makes once, for the ticks it saved (one statement: every tick saved is
-- assessed with it, and none that was not), and whatever their number one round trip.

CREATE OR REPLACE FUNCTION ledger_functions_version() RETURNS int
LANGUAGE sql IMMUTABLE AS $$ SELECT 7 $$;

-- record_batch: every tick (p_maneuver_ids[i], p_ks[i]) of the rows, the ticks in the order
-- they first appear, each with its rows (its global cost p_costs[i], the same on each of
-- them) as ledger_record_ticks records it; a tick whose maneuver is not in p_saved (its
-- save was refused: another writer moved the maneuver on) takes none.
CREATE OR REPLACE FUNCTION ledger_record_batch(
    p_saved text[], p_maneuver_ids text[], p_ks int[], p_costs float8[], p_period_ids text[],
    p_vehicle_ids text[], p_c float8[], p_m float8[], p_mbar float8[], p_p float8[],
    p_e float8[], p_now bigint
) RETURNS TABLE (maneuver_id text, period_id text, vehicle_id text, charge_tokens bigint)
LANGUAGE plpgsql AS $$
#variable_conflict use_column
DECLARE
    tick record;
    pers text[];
    vs text[];
    cs float8[];
    ms float8[];
    mbs float8[];
    ps float8[];
    es float8[];
BEGIN
    FOR tick IN
        SELECT u.mid, u.k, min(u.cost) AS cost
        FROM unnest(p_maneuver_ids, p_ks, p_costs) WITH ORDINALITY AS u(mid, k, cost, ord)
        WHERE u.mid = ANY(p_saved)
        GROUP BY u.mid, u.k ORDER BY min(u.ord)
    LOOP
        SELECT array_agg(u.q ORDER BY u.ord), array_agg(u.v ORDER BY u.ord),
               array_agg(u.c ORDER BY u.ord), array_agg(u.m ORDER BY u.ord),
               array_agg(u.mb ORDER BY u.ord), array_agg(u.pr ORDER BY u.ord),
               array_agg(u.e ORDER BY u.ord)
        INTO pers, vs, cs, ms, mbs, ps, es
        FROM unnest(p_maneuver_ids, p_ks, p_period_ids, p_vehicle_ids, p_c, p_m, p_mbar, p_p,
                    p_e) WITH ORDINALITY AS u(mid, k, q, v, c, m, mb, pr, e, ord)
        WHERE u.mid = tick.mid AND u.k = tick.k;
        RETURN QUERY SELECT tick.mid, r.period_id, r.vehicle_id, r.charge_tokens
        FROM ledger_record_ticks(tick.mid, tick.k, tick.cost, pers, vs, cs, ms, mbs, ps, es,
                                 p_now) AS r;
    END LOOP;
END $$;
