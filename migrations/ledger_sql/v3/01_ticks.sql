-- Ticks at the database's speed (migration 0012). ledger_record_tick keeps v2's signature,
-- rows, checks and journal, and does less per call:
-- * the last tick of the maneuver is read from the end of its index (v2's max(k) read
--   every row of the maneuver so far, so a tick cost grew with k);
-- * the tolls are read once, for the charges and for the participant check together;
-- * the rows no longer pay a foreign-key check each (0012 drops ledger_assessments'
--   key to ledger_periods): the function holds the period row FOR UPDATE while it
--   writes them, a period is never deleted, and verify() checks that every
--   assessment belongs to a toll of its period, which the key never checked.

CREATE OR REPLACE FUNCTION ledger_functions_version() RETURNS int
LANGUAGE sql IMMUTABLE AS $$ SELECT 3 $$;

-- record_assessments: one row per driver, charged by the period's frozen rule.
CREATE OR REPLACE FUNCTION ledger_record_tick(
    p_period_id text, p_maneuver_id text, p_k int, p_global_cost float8,
    p_vehicle_ids text[], p_c float8[], p_m float8[], p_mbar float8[], p_p float8[],
    p_e float8[], p_now bigint
) RETURNS TABLE (vehicle_id text, charge_tokens bigint) LANGUAGE plpgsql AS $$
#variable_conflict use_column
DECLARE
    per ledger_periods;
    last int;
    missing text;
    matched bigint;
    seqs bigint[];
    charges bigint[];
BEGIN
    SELECT * INTO per FROM ledger_periods WHERE id = p_period_id FOR UPDATE;
    IF NOT FOUND THEN
        PERFORM ledger_fail('NotFound', 'unknown period ' || p_period_id);
    END IF;
    IF EXISTS (SELECT 1 FROM ledger_assessments WHERE period_id = p_period_id
               AND maneuver_id = p_maneuver_id AND k = p_k) THEN
        PERFORM ledger_check_same_tick(p_period_id, p_maneuver_id, p_k, p_global_cost,
                                       p_vehicle_ids, p_c, p_m, p_mbar, p_p, p_e);
        RETURN QUERY SELECT a.vehicle_id::text, a.charge_tokens FROM ledger_assessments a
            WHERE a.period_id = p_period_id AND a.maneuver_id = p_maneuver_id AND a.k = p_k
            ORDER BY a.seq;
        RETURN;
    END IF;
    IF per.status <> 'open' THEN
        PERFORM ledger_fail('PeriodClosed', format('period %s is %s', p_period_id, per.status));
    END IF;
    IF p_now >= per.expires_at_us THEN
        PERFORM ledger_fail('PeriodExpired', format(
            'period %s passed its deadline: it takes no charge', p_period_id));
    END IF;
    SELECT a.k INTO last FROM ledger_assessments a
    WHERE a.period_id = p_period_id AND a.maneuver_id = p_maneuver_id
    ORDER BY a.k DESC LIMIT 1;
    IF last IS NOT NULL AND p_k <= last THEN
        PERFORM ledger_fail('OutOfOrder', format(
            'tick %s%s is not after the last tick %s', p_k,
            CASE WHEN p_maneuver_id = '' THEN '' ELSE ' of maneuver ' || p_maneuver_id END,
            last));
    END IF;
    SELECT array_agg(ledger_charge_tokens(t.toll_tokens, t.charged_tokens, u.m, u.c,
            per.charge_fraction_per_tick, per.deviation_exponent, per.cost_weight)
            ORDER BY u.ord), count(t.vehicle_id)
    INTO charges, matched
    FROM unnest(p_vehicle_ids, p_m, p_c) WITH ORDINALITY AS u(v, m, c, ord)
    LEFT JOIN ledger_period_tolls t ON t.period_id = p_period_id AND t.vehicle_id = u.v;
    IF matched < cardinality(p_vehicle_ids) THEN
        SELECT string_agg(v, ', ' ORDER BY v COLLATE "C") INTO missing
        FROM (SELECT v FROM unnest(p_vehicle_ids) AS v
              WHERE NOT EXISTS (SELECT 1 FROM ledger_period_tolls t
                                WHERE t.period_id = p_period_id AND t.vehicle_id = v)
              ORDER BY v COLLATE "C" LIMIT 10) AS m;
        PERFORM ledger_fail('NotFound', format('not participants of %s: %s', p_period_id,
                                                missing));
    END IF;
    seqs := ARRAY(SELECT nextval('ledger_journal_seq')
                  FROM generate_series(1, cardinality(p_vehicle_ids)));
    INSERT INTO ledger_assessments (seq, tx_id, period_id, vehicle_id, maneuver_id, k,
        global_cost, individual_cost, compliance, compliance_avg, compliance_probability,
        error, charge_tokens, created_at_us, hash)
    SELECT u.s, ledger_tx_id(), p_period_id, u.v, p_maneuver_id, p_k, p_global_cost, u.c,
        u.m, u.mb, u.p, u.e, u.charge, p_now,
        ledger_assessment_hash(u.s, p_period_id, u.v, p_k, p_global_cost, u.c, u.m, u.mb,
            u.p, u.e, u.charge, p_now, p_maneuver_id)
    FROM unnest(seqs, p_vehicle_ids, p_c, p_m, p_mbar, p_p, p_e, charges)
        AS u(s, v, c, m, mb, p, e, charge);
    UPDATE ledger_period_tolls t SET charged_tokens = t.charged_tokens + u.charge
    FROM unnest(p_vehicle_ids, charges) AS u(v, charge)
    WHERE t.period_id = p_period_id AND t.vehicle_id = u.v AND u.charge > 0;
    RETURN QUERY SELECT u.v, u.charge FROM unnest(p_vehicle_ids, charges) AS u(v, charge);
    UPDATE ledger_periods SET last_k = p_k WHERE id = p_period_id;
END $$;
