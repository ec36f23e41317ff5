-- A period is a trip: it spans many maneuvers, each numbering its ticks from 0. A tick is
-- keyed by (period, maneuver, k); maneuver '' is a tick of no maneuver (the rows written
-- before maneuver ids, and the ledger used on its own). Replaces v1's record_tick and
-- check_same_tick; the hash of a row of a maneuver also covers the maneuver, last (a row
-- of none keeps v1's hash: concat_ws skips the NULL).

DROP FUNCTION IF EXISTS ledger_record_tick(text, int, float8, text[], float8[], float8[],
    float8[], float8[], float8[], bigint);
DROP FUNCTION IF EXISTS ledger_check_same_tick(text, int, float8, text[], float8[], float8[],
    float8[], float8[], float8[]);

CREATE OR REPLACE FUNCTION ledger_assessment_hash(
    seq bigint, period_id text, vehicle_id text, k int, global_cost float8,
    individual_cost float8, compliance float8, compliance_avg float8,
    compliance_probability float8, error float8, charge bigint, created_at_us bigint,
    maneuver_id text
) RETURNS text LANGUAGE sql STABLE AS $$
    SELECT encode(sha256(convert_to(concat_ws('|', 'A', seq, period_id, vehicle_id, k,
        ledger_f8(global_cost), ledger_f8(individual_cost), ledger_f8(compliance),
        ledger_f8(compliance_avg), ledger_f8(compliance_probability), ledger_f8(error),
        charge, created_at_us, NULLIF(maneuver_id, '')), 'UTF8')), 'hex')
$$;

CREATE OR REPLACE FUNCTION ledger_check_same_tick(
    p_period_id text, p_maneuver_id text, p_k int, p_global_cost float8,
    p_vehicle_ids text[], p_c float8[], p_m float8[], p_mbar float8[], p_p float8[],
    p_e float8[]
) RETURNS void LANGUAGE plpgsql AS $$
#variable_conflict use_column
DECLARE
    field text;
BEGIN
    IF (SELECT array_agg(vehicle_id::text ORDER BY vehicle_id COLLATE "C") FROM ledger_assessments
        WHERE period_id = p_period_id AND maneuver_id = p_maneuver_id AND k = p_k)
       IS DISTINCT FROM (SELECT array_agg(v ORDER BY v COLLATE "C") FROM unnest(p_vehicle_ids) AS v) THEN
        field := 'participants';
    ELSIF EXISTS (SELECT 1 FROM ledger_assessments WHERE period_id = p_period_id
                  AND maneuver_id = p_maneuver_id AND k = p_k
                  AND global_cost <> p_global_cost) THEN
        field := 'global_cost';
    ELSE
        SELECT CASE
            WHEN a.individual_cost <> u.c THEN 'individual_cost'
            WHEN a.compliance <> u.m THEN 'compliance'
            WHEN a.compliance_avg <> u.mb THEN 'compliance_avg'
            WHEN a.compliance_probability <> u.p THEN 'compliance_probability'
            ELSE 'error' END || ' of ' || a.vehicle_id
        INTO field
        FROM unnest(p_vehicle_ids, p_c, p_m, p_mbar, p_p, p_e) AS u(v, c, m, mb, p, e)
        JOIN ledger_assessments a ON a.period_id = p_period_id
            AND a.maneuver_id = p_maneuver_id AND a.k = p_k AND a.vehicle_id = u.v
        WHERE (a.individual_cost, a.compliance, a.compliance_avg, a.compliance_probability,
               a.error) <> (u.c, u.m, u.mb, u.p, u.e)
        ORDER BY a.vehicle_id COLLATE "C" LIMIT 1;
    END IF;
    IF field IS NOT NULL THEN
        PERFORM ledger_fail('IdempotencyConflict', format(
            'tick %s%s of %s was recorded with another %s', p_k,
            CASE WHEN p_maneuver_id = '' THEN '' ELSE ' of maneuver ' || p_maneuver_id END,
            p_period_id, field), field);
    END IF;
END $$;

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
    SELECT max(a.k) INTO last FROM ledger_assessments a
    WHERE a.period_id = p_period_id AND a.maneuver_id = p_maneuver_id;
    IF last IS NOT NULL AND p_k <= last THEN
        PERFORM ledger_fail('OutOfOrder', format(
            'tick %s%s is not after the last tick %s', p_k,
            CASE WHEN p_maneuver_id = '' THEN '' ELSE ' of maneuver ' || p_maneuver_id END,
            last));
    END IF;
    SELECT string_agg(v, ', ' ORDER BY v COLLATE "C") INTO missing
    FROM (SELECT v FROM unnest(p_vehicle_ids) AS v
          WHERE NOT EXISTS (SELECT 1 FROM ledger_period_tolls t
                            WHERE t.period_id = p_period_id AND t.vehicle_id = v)
          ORDER BY v COLLATE "C" LIMIT 10) AS m;
    IF missing IS NOT NULL THEN
        PERFORM ledger_fail('NotFound', format('not participants of %s: %s', p_period_id,
                                                missing));
    END IF;
    SELECT array_agg(ledger_charge_tokens(t.toll_tokens, t.charged_tokens, u.m, u.c,
            per.charge_fraction_per_tick, per.deviation_exponent, per.cost_weight)
            ORDER BY u.ord)
    INTO charges
    FROM unnest(p_vehicle_ids, p_m, p_c) WITH ORDINALITY AS u(v, m, c, ord)
    JOIN ledger_period_tolls t ON t.period_id = p_period_id AND t.vehicle_id = u.v;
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
