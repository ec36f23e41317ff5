-- Version 5: a toll's commit carries its period's deadline in the journal.
--
-- The period's deadline lived in ledger_periods alone, which no hash covers: a deadline
-- moved there (by whoever can write the table) went unseen by verify(). From this version
-- on, each commit of a period is a pending transfer whose expires_at_us is the period's
-- deadline, hashed with the row; it is resolved by its period, never by the expiry scan
-- of client pending transfers (no row in ledger_pending_timeouts), as in ledger/periods.py.

CREATE OR REPLACE FUNCTION ledger_functions_version() RETURNS int
LANGUAGE sql IMMUTABLE AS $$ SELECT 5 $$;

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
