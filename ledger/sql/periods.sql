-- Periods: tolls committed, ticks assessed and charged, settlement, expiry.
--
-- The live definition of every ledger function on PostgreSQL, each once: what
-- Ledger.setup() installs and what the migrations have made of a database (their
-- history, one folder per released version, is migrations/ledger_sql/vN; a change is a
-- new folder there, a migration, and the definition here edited to match;
-- tests/ledger/test_ledger_sql.py checks the two agree).
--
-- Each function does what the SQLite path (ledger/transfers.py, ledger/periods.py,
-- ledger/sealing.py) does, with the same checks in the same order, the same rows and
-- the same hashes (ledger/journal.py); tests/ledger/test_ledger_agreement.py proves it.
-- Expected failures raise P0001 with HINT = the ledger.errors class name and
-- DETAIL = 'field=...;index=...' (the differing field of an idempotency conflict, the
-- failing transfer of a batch). Writers lock only the rows they change (accounts in id
-- order, a period row first when they touch one); no writer touches ledger_chain_head,
-- which only the sealer updates. Journal rows take their seq from ledger_journal_seq
-- after every check has passed and their tx_id from the writing transaction.

-- Journal rows of a period operation, built in memory, written with one INSERT.
CREATE OR REPLACE FUNCTION ledger_insert_transfer_rows(
    p_ids text[], p_kinds text[], p_debits int[], p_credits int[], p_amounts bigint[],
    p_pending_ids text[], p_period_id text, p_now bigint, p_dba bigint[], p_dav bigint[],
    p_cba bigint[], p_cav bigint[]
) RETURNS void LANGUAGE plpgsql AS $$
DECLARE
    n int := coalesce(array_length(p_ids, 1), 0);
    seqs bigint[];
    tx bigint := ledger_tx_id();
BEGIN
    IF n = 0 THEN
        RETURN;
    END IF;
    seqs := ARRAY(SELECT nextval('ledger_journal_seq') FROM generate_series(1, n));
    INSERT INTO ledger_transfers (id, seq, tx_id, kind, debit_account_id, credit_account_id,
        amount_tokens, pending_id, period_id, created_at_us, expires_at_us,
        debit_balance_after_tokens, debit_available_after_tokens,
        credit_balance_after_tokens, credit_available_after_tokens, hash)
    SELECT u.id, seqs[u.ord], tx, u.kind, u.debit, u.credit, u.amount, u.pending_id,
        p_period_id, p_now, NULL, u.dba, u.dav, u.cba, u.cav,
        ledger_transfer_hash(seqs[u.ord], u.id, u.kind, u.debit, u.credit, u.amount,
            u.pending_id, p_period_id, p_now, NULL, u.dba, u.dav, u.cba, u.cav)
    FROM unnest(p_ids, p_kinds, p_debits, p_credits, p_amounts, p_pending_ids, p_dba, p_dav,
                p_cba, p_cav)
        WITH ORDINALITY AS u(id, kind, debit, credit, amount, pending_id, dba, dav, cba, cav,
                             ord)
    ORDER BY u.ord;
END $$;

CREATE OR REPLACE FUNCTION ledger_period_rows(p_period_id text)
RETURNS TABLE (status text, opened_at_us bigint, expires_at_us bigint, resolved_at_us bigint,
    last_k int, redistribute boolean, vehicle_id text, is_human boolean, toll_tokens bigint,
    charged_tokens bigint, pending_transfer_id text)
LANGUAGE sql STABLE AS $$
    SELECT p.status, p.opened_at_us, p.expires_at_us, p.resolved_at_us, p.last_k,
        p.redistribute, t.vehicle_id, t.is_human, t.toll_tokens, t.charged_tokens,
        t.pending_transfer_id
    FROM ledger_periods p JOIN ledger_period_tolls t ON t.period_id = p.id
    WHERE p.id = p_period_id
    ORDER BY t.vehicle_id COLLATE "C"
$$;

CREATE OR REPLACE FUNCTION ledger_check_same_tolls(
    p_period_id text, p_vehicle_ids text[], p_tolls bigint[]
) RETURNS void LANGUAGE plpgsql AS $$
#variable_conflict use_column
DECLARE
    differing text;
BEGIN
    IF (SELECT array_agg(vehicle_id::text ORDER BY vehicle_id COLLATE "C") FROM ledger_period_tolls
        WHERE period_id = p_period_id)
       IS DISTINCT FROM (SELECT array_agg(v ORDER BY v COLLATE "C") FROM unnest(p_vehicle_ids) AS v) THEN
        PERFORM ledger_fail('IdempotencyConflict', format(
            'period %s was opened with other participants', p_period_id), 'participants');
    END IF;
    SELECT t.vehicle_id INTO differing
    FROM unnest(p_vehicle_ids, p_tolls) AS u(v, toll)
    JOIN ledger_period_tolls t ON t.period_id = p_period_id AND t.vehicle_id = u.v
    WHERE t.toll_tokens <> CASE WHEN t.is_human THEN u.toll ELSE 0 END
    ORDER BY t.vehicle_id COLLATE "C" LIMIT 1;
    IF differing IS NOT NULL THEN
        PERFORM ledger_fail('IdempotencyConflict', format(
            'period %s was opened with another toll for %s', p_period_id, differing),
            'toll_tokens of ' || differing);
    END IF;
END $$;

-- open_period: each human driver with a positive toll commits it (wallet -> escrow), the
-- commit carrying the period's deadline (hashed with it: verify() compares the two).
CREATE OR REPLACE FUNCTION ledger_open_period(
    p_period_id text, p_vehicle_ids text[], p_tolls bigint[], p_fraction float8,
    p_exponent float8, p_weight float8, p_redistribute boolean, p_timeout_us bigint,
    p_now bigint, p_max bigint
) RETURNS TABLE (status text, opened_at_us bigint, expires_at_us bigint,
    resolved_at_us bigint, last_k int, redistribute boolean, vehicle_id text,
    is_human boolean, toll_tokens bigint, charged_tokens bigint, pending_transfer_id text)
LANGUAGE plpgsql AS $$
#variable_conflict use_column
DECLARE
    w record;
    after ledger_accounts;
    escrow ledger_accounts;
    missing text;
    ids text[] := '{}';
    debits int[] := '{}';
    amounts bigint[] := '{}';
    dba bigint[] := '{}';
    dav bigint[] := '{}';
    committed bigint := 0;
BEGIN
    PERFORM 1 FROM ledger_accounts
    WHERE code = 'escrow' OR code = ANY(ARRAY(SELECT 'wallet:' || v FROM unnest(p_vehicle_ids) v))
    ORDER BY id FOR UPDATE;
    IF EXISTS (SELECT 1 FROM ledger_periods WHERE id = p_period_id) THEN
        PERFORM ledger_check_same_tolls(p_period_id, p_vehicle_ids, p_tolls);
        RETURN QUERY SELECT * FROM ledger_period_rows(p_period_id);
        RETURN;
    END IF;
    SELECT string_agg('wallet:' || v, ', ' ORDER BY v COLLATE "C") INTO missing
    FROM (SELECT v FROM unnest(p_vehicle_ids) AS v
          WHERE NOT EXISTS (SELECT 1 FROM ledger_accounts WHERE code = 'wallet:' || v)
          ORDER BY v COLLATE "C" LIMIT 10) AS m;
    IF missing IS NOT NULL THEN
        PERFORM ledger_fail('NotFound', 'unknown account(s): ' || missing);
    END IF;
    SELECT * INTO escrow FROM ledger_accounts WHERE code = 'escrow';
    FOR w IN
        SELECT a.*, u.v, CASE WHEN a.is_human THEN u.toll ELSE 0 END AS toll
        FROM unnest(p_vehicle_ids, p_tolls) AS u(v, toll)
        JOIN ledger_accounts a ON a.code = 'wallet:' || u.v
        ORDER BY u.v COLLATE "C"
    LOOP
        CONTINUE WHEN w.toll = 0;
        escrow.credits_pending_tokens := escrow.credits_pending_tokens + w.toll;
        after := ROW(w.id, w.code, w.kind, w.vehicle_id, w.is_human,
            w.debits_pending_tokens + w.toll, w.debits_posted_tokens,
            w.credits_pending_tokens, w.credits_posted_tokens, w.created_at_us)::ledger_accounts;
        IF NOT ledger_account_ok(after, true, p_max) THEN
            PERFORM ledger_check_account(after, true, p_max, NULL);
        END IF;
        IF NOT ledger_account_ok(escrow, false, p_max) THEN
            PERFORM ledger_check_account(escrow, false, p_max, NULL);
        END IF;
        committed := committed + w.toll;
        ids := ids || (p_period_id || ':commit:' || w.v);
        debits := debits || w.id;
        amounts := amounts || w.toll;
        dba := dba || (w.credits_posted_tokens - w.debits_posted_tokens);
        dav := dav || (w.credits_posted_tokens - w.debits_posted_tokens
                       - w.debits_pending_tokens - w.toll);
    END LOOP;
    INSERT INTO ledger_periods (id, status, opened_at_us, expires_at_us, resolved_at_us, last_k,
        charge_fraction_per_tick, deviation_exponent, cost_weight, redistribute)
    VALUES (p_period_id, 'open', p_now, p_now + p_timeout_us, NULL, NULL, p_fraction,
        p_exponent, p_weight, p_redistribute);
    PERFORM ledger_insert_transfer_rows(ids,
        array_fill('pending'::text, ARRAY[cardinality(ids)]),
        debits, array_fill(escrow.id, ARRAY[cardinality(ids)]), amounts,
        array_fill(NULL::text, ARRAY[cardinality(ids)]), p_period_id, p_now, dba, dav,
        array_fill(escrow.credits_posted_tokens - escrow.debits_posted_tokens,
                   ARRAY[cardinality(ids)]),
        array_fill(escrow.credits_posted_tokens - escrow.debits_posted_tokens
                   - escrow.debits_pending_tokens, ARRAY[cardinality(ids)]),
        p_now + p_timeout_us);
    UPDATE ledger_accounts a SET debits_pending_tokens = a.debits_pending_tokens + u.toll
    FROM unnest(debits, amounts) AS u(id, toll) WHERE a.id = u.id;
    UPDATE ledger_accounts SET credits_pending_tokens = credits_pending_tokens + committed
    WHERE id = escrow.id AND committed > 0;
    INSERT INTO ledger_period_tolls (period_id, vehicle_id, account_id, is_human, toll_tokens,
        charged_tokens, pending_transfer_id)
    SELECT p_period_id, u.v, a.id, a.is_human,
        CASE WHEN a.is_human THEN u.toll ELSE 0 END, 0,
        CASE WHEN a.is_human AND u.toll > 0 THEN p_period_id || ':commit:' || u.v END
    FROM unnest(p_vehicle_ids, p_tolls) AS u(v, toll)
    JOIN ledger_accounts a ON a.code = 'wallet:' || u.v;
    RETURN QUERY SELECT * FROM ledger_period_rows(p_period_id);
END $$;

CREATE OR REPLACE FUNCTION ledger_settlement_rows(p_period_id text)
RETURNS TABLE (status text, vehicle_id text, toll_tokens bigint, charged_tokens bigint,
    share_tokens bigint)
LANGUAGE sql STABLE AS $$
    SELECT p.status, t.vehicle_id, t.toll_tokens, t.charged_tokens, s.amount_tokens
    FROM ledger_periods p
    LEFT JOIN ledger_period_tolls t
        ON t.period_id = p.id AND t.pending_transfer_id IS NOT NULL
    LEFT JOIN ledger_transfers s ON s.id = p.id || ':share:' || t.vehicle_id
    WHERE p.id = p_period_id
    ORDER BY t.vehicle_id COLLATE "C"
$$;

-- Resolve every toll of a locked open period: 'close' posts the charges (or voids),
-- moves their sum to the pool and shares it out when asked; 'expire' releases all.
CREATE OR REPLACE FUNCTION ledger_resolve_period(
    per ledger_periods, p_how text, p_now bigint, p_max bigint
) RETURNS void LANGUAGE plpgsql AS $$
#variable_conflict use_column
DECLARE
    t record;
    w ledger_accounts;
    escrow ledger_accounts;
    pool ledger_accounts;
    wallets ledger_accounts[] := '{}';
    vehicles text[] := '{}';
    kept bigint[] := '{}';
    ids text[] := '{}'; kinds text[] := '{}'; debits int[] := '{}'; credits int[] := '{}';
    amounts bigint[] := '{}'; pendings text[] := '{}';
    dba bigint[] := '{}'; dav bigint[] := '{}'; cba bigint[] := '{}'; cav bigint[] := '{}';
    collected bigint := 0;
    weight_total numeric;
    share bigint;
    i int;
BEGIN
    PERFORM 1 FROM ledger_accounts
    WHERE code IN ('escrow', 'pool')
       OR id IN (SELECT account_id FROM ledger_period_tolls WHERE period_id = per.id)
    ORDER BY id FOR UPDATE;
    SELECT * INTO escrow FROM ledger_accounts WHERE code = 'escrow';
    SELECT * INTO pool FROM ledger_accounts WHERE code = 'pool';
    FOR t IN
        SELECT pt.*, a AS wallet FROM ledger_period_tolls pt
        JOIN ledger_accounts a ON a.id = pt.account_id
        WHERE pt.period_id = per.id AND pt.pending_transfer_id IS NOT NULL
        ORDER BY pt.vehicle_id COLLATE "C"
    LOOP
        w := t.wallet;
        w.debits_pending_tokens := w.debits_pending_tokens - t.toll_tokens;
        escrow.credits_pending_tokens := escrow.credits_pending_tokens - t.toll_tokens;
        IF p_how = 'expire' THEN
            ids := ids || (per.id || ':expire:' || t.vehicle_id);
            kinds := kinds || 'expire'::text;
            amounts := amounts || t.toll_tokens;
        ELSIF t.charged_tokens > 0 THEN
            w.debits_posted_tokens := w.debits_posted_tokens + t.charged_tokens;
            escrow.credits_posted_tokens := escrow.credits_posted_tokens + t.charged_tokens;
            ids := ids || (per.id || ':post:' || t.vehicle_id);
            kinds := kinds || 'post'::text;
            amounts := amounts || t.charged_tokens;
        ELSE
            ids := ids || (per.id || ':void:' || t.vehicle_id);
            kinds := kinds || 'void'::text;
            amounts := amounts || t.toll_tokens;
        END IF;
        IF NOT ledger_account_ok(w, true, p_max) THEN
            PERFORM ledger_check_account(w, true, p_max, NULL);
        END IF;
        IF NOT ledger_account_ok(escrow, false, p_max) THEN
            PERFORM ledger_check_account(escrow, false, p_max, NULL);
        END IF;
        debits := debits || w.id; credits := credits || escrow.id;
        pendings := pendings || t.pending_transfer_id;
        dba := dba || (w.credits_posted_tokens - w.debits_posted_tokens);
        dav := dav || (w.credits_posted_tokens - w.debits_posted_tokens - w.debits_pending_tokens);
        cba := cba || (escrow.credits_posted_tokens - escrow.debits_posted_tokens);
        cav := cav || (escrow.credits_posted_tokens - escrow.debits_posted_tokens
                       - escrow.debits_pending_tokens);
        IF p_how = 'close' THEN
            collected := collected + t.charged_tokens;
        END IF;
        wallets := wallets || w;
        vehicles := vehicles || t.vehicle_id::text;
        kept := kept || (t.toll_tokens - t.charged_tokens);
    END LOOP;
    IF collected > 0 THEN
        escrow.debits_posted_tokens := escrow.debits_posted_tokens + collected;
        pool.credits_posted_tokens := pool.credits_posted_tokens + collected;
        IF NOT ledger_account_ok(escrow, true, p_max) THEN
            PERFORM ledger_check_account(escrow, true, p_max, NULL);
        END IF;
        IF NOT ledger_account_ok(pool, false, p_max) THEN
            PERFORM ledger_check_account(pool, false, p_max, NULL);
        END IF;
        ids := ids || (per.id || ':pool'); kinds := kinds || 'single'::text;
        debits := debits || escrow.id; credits := credits || pool.id;
        amounts := amounts || collected; pendings := pendings || NULL::text;
        dba := dba || (escrow.credits_posted_tokens - escrow.debits_posted_tokens);
        dav := dav || (escrow.credits_posted_tokens - escrow.debits_posted_tokens
                       - escrow.debits_pending_tokens);
        cba := cba || (pool.credits_posted_tokens - pool.debits_posted_tokens);
        cav := cav || (pool.credits_posted_tokens - pool.debits_posted_tokens
                       - pool.debits_pending_tokens);
    END IF;
    weight_total := (SELECT sum(x) FROM unnest(kept) AS x);
    IF p_how = 'close' AND per.redistribute AND collected > 0 AND weight_total > 0 THEN
        FOR i IN 1 .. cardinality(wallets) LOOP
            share := div(collected::numeric * kept[i], weight_total)::bigint;
            CONTINUE WHEN share = 0;
            w := wallets[i];
            pool.debits_posted_tokens := pool.debits_posted_tokens + share;
            w.credits_posted_tokens := w.credits_posted_tokens + share;
            IF NOT ledger_account_ok(pool, true, p_max) THEN
                PERFORM ledger_check_account(pool, true, p_max, NULL);
            END IF;
            IF NOT ledger_account_ok(w, false, p_max) THEN
                PERFORM ledger_check_account(w, false, p_max, NULL);
            END IF;
            wallets[i] := w;
            ids := ids || (per.id || ':share:' || vehicles[i]); kinds := kinds || 'single'::text;
            debits := debits || pool.id; credits := credits || w.id;
            amounts := amounts || share; pendings := pendings || NULL::text;
            dba := dba || (pool.credits_posted_tokens - pool.debits_posted_tokens);
            dav := dav || (pool.credits_posted_tokens - pool.debits_posted_tokens
                           - pool.debits_pending_tokens);
            cba := cba || (w.credits_posted_tokens - w.debits_posted_tokens);
            cav := cav || (w.credits_posted_tokens - w.debits_posted_tokens
                           - w.debits_pending_tokens);
        END LOOP;
    END IF;
    PERFORM ledger_insert_transfer_rows(ids, kinds, debits, credits, amounts, pendings,
                                        per.id, p_now, dba, dav, cba, cav);
    UPDATE ledger_accounts a SET
        debits_pending_tokens = u.debits_pending_tokens,
        debits_posted_tokens = u.debits_posted_tokens,
        credits_pending_tokens = u.credits_pending_tokens,
        credits_posted_tokens = u.credits_posted_tokens
    FROM unnest(wallets || escrow || pool) AS u WHERE a.id = u.id;
    UPDATE ledger_periods
    SET status = CASE WHEN p_how = 'close' THEN 'closed' ELSE 'expired' END,
        resolved_at_us = p_now
    WHERE id = per.id;
END $$;

-- close_period: settle an open period; past its deadline it is expired instead, and a
-- closed period (or one expired past its deadline) returns its settlement.
CREATE OR REPLACE FUNCTION ledger_close_period(p_period_id text, p_now bigint, p_max bigint)
RETURNS TABLE (status text, vehicle_id text, toll_tokens bigint, charged_tokens bigint,
    share_tokens bigint)
LANGUAGE plpgsql AS $$
#variable_conflict use_column
DECLARE
    per ledger_periods;
    overdue boolean;
BEGIN
    SELECT * INTO per FROM ledger_periods WHERE id = p_period_id FOR UPDATE;
    IF NOT FOUND THEN
        PERFORM ledger_fail('NotFound', 'unknown period ' || p_period_id);
    END IF;
    overdue := p_now >= per.expires_at_us;
    IF per.status = 'open' THEN
        PERFORM ledger_resolve_period(per, CASE WHEN overdue THEN 'expire' ELSE 'close' END,
                                      p_now, p_max);
    ELSIF NOT (per.status = 'closed' OR overdue) THEN
        PERFORM ledger_fail('PeriodClosed', format('period %s is %s', p_period_id, per.status));
    END IF;
    RETURN QUERY SELECT * FROM ledger_settlement_rows(p_period_id);
END $$;

CREATE OR REPLACE FUNCTION ledger_expire_period(p_period_id text, p_now bigint, p_max bigint)
RETURNS TABLE (status text, vehicle_id text, toll_tokens bigint, charged_tokens bigint,
    share_tokens bigint)
LANGUAGE plpgsql AS $$
#variable_conflict use_column
DECLARE
    per ledger_periods;
BEGIN
    SELECT * INTO per FROM ledger_periods WHERE id = p_period_id FOR UPDATE;
    IF NOT FOUND THEN
        PERFORM ledger_fail('NotFound', 'unknown period ' || p_period_id);
    END IF;
    IF per.status = 'open' THEN
        PERFORM ledger_resolve_period(per, 'expire', p_now, p_max);
    ELSIF per.status <> 'expired' THEN
        PERFORM ledger_fail('PeriodClosed', format('period %s is %s', p_period_id, per.status));
    END IF;
    RETURN QUERY SELECT * FROM ledger_settlement_rows(p_period_id);
END $$;

-- The scheduler's call: expire up to p_limit open periods and up to p_limit client
-- pending transfers past their deadline. SKIP LOCKED lets several replicas run it.
CREATE OR REPLACE FUNCTION ledger_expire_due(p_now bigint, p_limit int, p_max bigint)
RETURNS TABLE (what text, id text) LANGUAGE plpgsql AS $$
#variable_conflict use_column
DECLARE
    per ledger_periods;
    pend ledger_transfers;
    due text;
BEGIN
    FOR per IN
        SELECT * FROM ledger_periods
        WHERE status = 'open' AND expires_at_us <= p_now
        ORDER BY expires_at_us, id COLLATE "C" LIMIT p_limit FOR UPDATE SKIP LOCKED
    LOOP
        PERFORM ledger_resolve_period(per, 'expire', p_now, p_max);
        what := 'period'; id := per.id;
        RETURN NEXT;
    END LOOP;
    FOR due IN
        SELECT pending_id FROM ledger_pending_timeouts
        WHERE expires_at_us <= p_now ORDER BY expires_at_us, pending_id COLLATE "C" LIMIT p_limit
    LOOP
        SELECT * INTO pend FROM ledger_transfers WHERE ledger_transfers.id = due;
        PERFORM 1 FROM ledger_accounts
        WHERE ledger_accounts.id IN (pend.debit_account_id, pend.credit_account_id)
        ORDER BY ledger_accounts.id FOR UPDATE;
        -- resolved meanwhile by another scheduler: its deadline row is gone
        CONTINUE WHEN NOT EXISTS (SELECT 1 FROM ledger_pending_timeouts
                                  WHERE pending_id = due);
        PERFORM ledger_resolve_locked(NULL, due || ':expire', 'expire', pend,
                                      pend.amount_tokens, p_now, p_max);
        what := 'pending'; id := due;
        RETURN NEXT;
    END LOOP;
END $$;

-- A period is a trip: it spans many maneuvers, each numbering its ticks from 0. A tick is
-- keyed by (period, maneuver, k); maneuver '' is a tick of no maneuver (the rows written
-- before maneuver ids, and the ledger used on its own). Replaces v1's record_tick and
-- check_same_tick; the hash of a row of a maneuver also covers the maneuver, last (a row
-- of none keeps v1's hash: concat_ws skips the NULL).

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

-- Ticks at the database's speed (migration 0012). ledger_record_tick keeps v2's signature,
-- rows, checks and journal, and does less per call:
-- * the last tick of the maneuver is read from the end of its index (v2's max(k) read
--   every row of the maneuver so far, so a tick cost grew with k);
-- * the tolls are read once, for the charges and for the participant check together;
-- * the rows no longer pay a foreign-key check each (0012 drops ledger_assessments'
--   key to ledger_periods): the function holds the period row FOR UPDATE while it
--   writes them, a period is never deleted, and verify() checks that every
--   assessment belongs to a toll of its period, which the key never checked.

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

--
-- The period's deadline lived in ledger_periods alone, which no hash covers: a deadline
-- moved there (by whoever can write the table) went unseen by verify(). From this version
-- on, each commit of a period is a pending transfer whose expires_at_us is the period's
-- deadline, hashed with the row; it is resolved by its period, never by the expiry scan
-- of client pending transfers (no row in ledger_pending_timeouts), as in ledger/periods.py.

-- Journal rows of a period operation, each with the deadline p_expires (the commits).
CREATE OR REPLACE FUNCTION ledger_insert_transfer_rows(
    p_ids text[], p_kinds text[], p_debits int[], p_credits int[], p_amounts bigint[],
    p_pending_ids text[], p_period_id text, p_now bigint, p_dba bigint[], p_dav bigint[],
    p_cba bigint[], p_cav bigint[], p_expires bigint
) RETURNS void LANGUAGE plpgsql AS $$
DECLARE
    n int := coalesce(array_length(p_ids, 1), 0);
    seqs bigint[];
    tx bigint := ledger_tx_id();
BEGIN
    IF n = 0 THEN
        RETURN;
    END IF;
    seqs := ARRAY(SELECT nextval('ledger_journal_seq') FROM generate_series(1, n));
    INSERT INTO ledger_transfers (id, seq, tx_id, kind, debit_account_id, credit_account_id,
        amount_tokens, pending_id, period_id, created_at_us, expires_at_us,
        debit_balance_after_tokens, debit_available_after_tokens,
        credit_balance_after_tokens, credit_available_after_tokens, hash)
    SELECT u.id, seqs[u.ord], tx, u.kind, u.debit, u.credit, u.amount, u.pending_id,
        p_period_id, p_now, p_expires, u.dba, u.dav, u.cba, u.cav,
        ledger_transfer_hash(seqs[u.ord], u.id, u.kind, u.debit, u.credit, u.amount,
            u.pending_id, p_period_id, p_now, p_expires, u.dba, u.dav, u.cba, u.cav)
    FROM unnest(p_ids, p_kinds, p_debits, p_credits, p_amounts, p_pending_ids, p_dba, p_dav,
                p_cba, p_cav)
        WITH ORDINALITY AS u(id, kind, debit, credit, amount, pending_id, dba, dav, cba, cav,
                             ord)
    ORDER BY u.ord;
END $$;

-- A tick's assessment in one call, for every period it is assessed in (migration 0018):
-- the call that a tick's save makes on the row it saved (one statement: the tick and its
-- assessment commit together or not at all), and Ledger.record_ticks' one call.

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

-- The ticks of one instant in one call (migration 0019): the call that the save of an
-- instant's ticks makes once, for the ticks it saved (one statement: every tick saved is
-- assessed with it, and none that was not), and whatever their number one round trip.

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
