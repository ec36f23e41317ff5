-- A tick's assessment in one call, for every period it is assessed in (migration 0018):
-- the call that a tick's save makes on the row it saved (one statement: the tick and its
-- assessment commit together or not at all), and Ledger.record_ticks' one call.

CREATE OR REPLACE FUNCTION ledger_functions_version() RETURNS int
LANGUAGE sql IMMUTABLE AS $$ SELECT 6 $$;

-- record_ticks: tick k of a maneuver in each period of p_period_ids (one entry per row,
-- the periods in the order they first appear), each as ledger_record_tick records it; a
-- period closed or past its deadline that has not recorded the tick takes none (one row
-- with a NULL vehicle_id), as SQLite's ledger.periods.record_ticks skips it.
CREATE OR REPLACE FUNCTION ledger_record_ticks(
    p_maneuver_id text, p_k int, p_global_cost float8, p_period_ids text[],
    p_vehicle_ids text[], p_c float8[], p_m float8[], p_mbar float8[], p_p float8[],
    p_e float8[], p_now bigint
) RETURNS TABLE (period_id text, vehicle_id text, charge_tokens bigint) LANGUAGE plpgsql AS $$
#variable_conflict use_column
DECLARE
    per text;
    st text;
    deadline bigint;
    vs text[];
    cs float8[];
    ms float8[];
    mbs float8[];
    ps float8[];
    es float8[];
BEGIN
    FOR per IN
        SELECT u.p FROM unnest(p_period_ids) WITH ORDINALITY AS u(p, ord)
        GROUP BY u.p ORDER BY min(u.ord)
    LOOP
        SELECT lp.status, lp.expires_at_us INTO st, deadline
        FROM ledger_periods lp WHERE lp.id = per FOR UPDATE;
        IF FOUND AND (st <> 'open' OR p_now >= deadline) AND NOT EXISTS (
            SELECT 1 FROM ledger_assessments a
            WHERE a.period_id = per AND a.maneuver_id = p_maneuver_id AND a.k = p_k
        ) THEN
            period_id := per;
            vehicle_id := NULL;
            charge_tokens := NULL;
            RETURN NEXT;
            CONTINUE;
        END IF;
        SELECT array_agg(u.v ORDER BY u.ord), array_agg(u.c ORDER BY u.ord),
               array_agg(u.m ORDER BY u.ord), array_agg(u.mb ORDER BY u.ord),
               array_agg(u.pr ORDER BY u.ord), array_agg(u.e ORDER BY u.ord)
        INTO vs, cs, ms, mbs, ps, es
        FROM unnest(p_period_ids, p_vehicle_ids, p_c, p_m, p_mbar, p_p, p_e)
            WITH ORDINALITY AS u(q, v, c, m, mb, pr, e, ord)
        WHERE u.q = per;
        RETURN QUERY SELECT per, r.vehicle_id, r.charge_tokens
        FROM ledger_record_tick(per, p_maneuver_id, p_k, p_global_cost, vs, cs, ms, mbs, ps,
                                es, p_now) AS r;
    END LOOP;
END $$;
