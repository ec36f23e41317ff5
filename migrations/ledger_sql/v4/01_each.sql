-- Independent transfers in one call (migration 0013): what the ledger's client does
-- with the single transfers that its callers make at the same moment (group commit,
-- as TigerBeetle's clients batch their concurrent requests). Unlike a linked batch
-- (ledger_apply_transfers), each transfer stands alone: one that fails is answered its
-- error and the others still apply, in order, as if each had been its own call. Every
-- account the call names is locked first, in id order, so two calls never deadlock.

CREATE OR REPLACE FUNCTION ledger_functions_version() RETURNS int
LANGUAGE sql IMMUTABLE AS $$ SELECT 4 $$;

-- The common case of a combined call, a single or pending transfer between two known
-- accounts that passes its checks, is worked out in the function's own variables and
-- written set-wise (ledger_flush_each: one INSERT for the rows, one UPDATE for the
-- accounts). Anything else (a replay, an id seen earlier in the call, a post or void, an
-- unknown account, a failing check) first writes out what is pending, then runs v1's
-- own function for that transfer in a subtransaction, as a call of its own would, so
-- that its result or error, message included, is that of the one-transfer path.

-- Write out the rows worked out so far and the accounts' counters; the stored rows in
-- the order of their seq (the order they were worked out).
CREATE OR REPLACE FUNCTION ledger_flush_each(
    p_ids text[], p_seqs bigint[], p_kinds text[], p_debit_ids int[], p_credit_ids int[],
    p_amounts bigint[], p_expires bigint[], p_dba bigint[], p_dav bigint[], p_cba bigint[],
    p_cav bigint[], p_now bigint,
    a_id int[], a_dp bigint[], a_dpo bigint[], a_cp bigint[], a_cpo bigint[]
) RETURNS TABLE (
    error_class text, error_message text, error_detail text,
    id text, seq bigint, kind text, debit_account_id int, credit_account_id int,
    amount_tokens bigint, pending_id text, period_id text, created_at_us bigint,
    hash text, expires_at_us bigint, debit_balance_after_tokens bigint,
    debit_available_after_tokens bigint, credit_balance_after_tokens bigint,
    credit_available_after_tokens bigint
) LANGUAGE plpgsql AS $$
#variable_conflict use_column
DECLARE
    n int := coalesce(array_length(p_ids, 1), 0);
    stored int;
BEGIN
    IF n = 0 THEN
        RETURN;
    END IF;
    RETURN QUERY WITH ins AS (
        INSERT INTO ledger_transfers (id, seq, tx_id, kind, debit_account_id,
            credit_account_id, amount_tokens, pending_id, period_id, created_at_us,
            expires_at_us, debit_balance_after_tokens, debit_available_after_tokens,
            credit_balance_after_tokens, credit_available_after_tokens, hash)
        SELECT u.id, u.s, ledger_tx_id(), u.kind, u.d, u.c, u.amount, NULL, NULL, p_now,
            u.expires, u.dba, u.dav, u.cba, u.cav,
            ledger_transfer_hash(u.s, u.id, u.kind, u.d, u.c, u.amount, NULL, NULL, p_now,
                u.expires, u.dba, u.dav, u.cba, u.cav)
        FROM unnest(p_ids, p_seqs, p_kinds, p_debit_ids, p_credit_ids, p_amounts, p_expires,
                    p_dba, p_dav, p_cba, p_cav)
            AS u(id, s, kind, d, c, amount, expires, dba, dav, cba, cav)
        ON CONFLICT (id) DO NOTHING
        RETURNING *)
    SELECT NULL::text, NULL::text, NULL::text, f.id::text, f.seq, f.kind::text,
        f.debit_account_id, f.credit_account_id, f.amount_tokens, f.pending_id::text,
        f.period_id::text, f.created_at_us, f.hash::text, f.expires_at_us,
        f.debit_balance_after_tokens, f.debit_available_after_tokens,
        f.credit_balance_after_tokens, f.credit_available_after_tokens
    FROM ins AS f ORDER BY f.seq;
    GET DIAGNOSTICS stored = ROW_COUNT;
    IF stored < n THEN  -- an id committed meanwhile by another writer: decide again
        RAISE EXCEPTION 'a transfer id of the call was written concurrently'
            USING ERRCODE = 'serialization_failure';
    END IF;
    INSERT INTO ledger_pending_timeouts (pending_id, expires_at_us)
    SELECT u.id, u.expires FROM unnest(p_ids, p_kinds, p_expires) AS u(id, kind, expires)
    WHERE u.kind = 'pending' AND u.expires IS NOT NULL;
    UPDATE ledger_accounts a SET
        debits_pending_tokens = a_dp[array_position(a_id, a.id)],
        debits_posted_tokens = a_dpo[array_position(a_id, a.id)],
        credits_pending_tokens = a_cp[array_position(a_id, a.id)],
        credits_posted_tokens = a_cpo[array_position(a_id, a.id)]
    WHERE a.id = ANY(ARRAY(SELECT DISTINCT x FROM unnest(p_debit_ids || p_credit_ids) AS x));
END $$;

-- The accounts that transfers name by code or through their pending transfer, each
-- found by its index (v1's single query with OR scanned every account).
CREATE OR REPLACE FUNCTION ledger_lock_ids(p_codes text[], p_pending_ids text[])
RETURNS SETOF int LANGUAGE sql STABLE AS $$
    SELECT a.id FROM ledger_accounts a WHERE a.code = ANY(p_codes)
    UNION
    SELECT x.debit_account_id FROM ledger_transfers x WHERE x.id = ANY(p_pending_ids)
    UNION
    SELECT x.credit_account_id FROM ledger_transfers x WHERE x.id = ANY(p_pending_ids)
$$;

-- One row per transfer, in order: the stored transfer, or (id NULL) the error that
-- ledger_fail raised for it: its class (HINT), message and DETAIL.
CREATE OR REPLACE FUNCTION ledger_apply_each(
    p_ids text[], p_kinds text[], p_debits text[], p_credits text[], p_amounts bigint[],
    p_pending_ids text[], p_timeouts bigint[], p_now bigint, p_max bigint
) RETURNS TABLE (
    error_class text, error_message text, error_detail text,
    id text, seq bigint, kind text, debit_account_id int, credit_account_id int,
    amount_tokens bigint, pending_id text, period_id text, created_at_us bigint,
    hash text, expires_at_us bigint, debit_balance_after_tokens bigint,
    debit_available_after_tokens bigint, credit_balance_after_tokens bigint,
    credit_available_after_tokens bigint
) LANGUAGE plpgsql AS $$
#variable_conflict use_column
DECLARE
    i int;
    t ledger_transfers;
    a_id int[];
    a_code text[];
    a_issuance boolean[];
    a_dp bigint[];
    a_dpo bigint[];
    a_cp bigint[];
    a_cpo bigint[];
    existing text[];
    seen text[] := '{}';
    r_id text[] := '{}';
    r_seq bigint[] := '{}';
    r_kind text[] := '{}';
    r_d int[] := '{}';
    r_c int[] := '{}';
    r_amount bigint[] := '{}';
    r_expires bigint[] := '{}';
    r_dba bigint[] := '{}';
    r_dav bigint[] := '{}';
    r_cba bigint[] := '{}';
    r_cav bigint[] := '{}';
    di int;
    ci int;
    d_dp bigint;
    d_dpo bigint;
    c_cp bigint;
    c_cpo bigint;
    fast boolean;
BEGIN
    SELECT array_agg(x.id ORDER BY x.id), array_agg(x.code ORDER BY x.id),
        array_agg(x.kind = 'issuance' ORDER BY x.id),
        array_agg(x.debits_pending_tokens ORDER BY x.id),
        array_agg(x.debits_posted_tokens ORDER BY x.id),
        array_agg(x.credits_pending_tokens ORDER BY x.id),
        array_agg(x.credits_posted_tokens ORDER BY x.id)
    INTO a_id, a_code, a_issuance, a_dp, a_dpo, a_cp, a_cpo
    FROM (SELECT * FROM ledger_accounts WHERE ledger_accounts.id IN (SELECT ledger_lock_ids(
              p_debits || p_credits, p_pending_ids))
          ORDER BY ledger_accounts.id FOR UPDATE) AS x;
    a_id := coalesce(a_id, '{}');
    existing := ARRAY(SELECT x.id FROM ledger_transfers x WHERE x.id = ANY(p_ids));
    FOR i IN 1 .. coalesce(array_length(p_ids, 1), 0) LOOP
        di := array_position(a_code, p_debits[i]);
        ci := array_position(a_code, p_credits[i]);
        fast := p_kinds[i] IN ('single', 'pending') AND di IS NOT NULL AND ci IS NOT NULL
            AND di <> ci AND NOT p_ids[i] = ANY(existing) AND NOT p_ids[i] = ANY(seen);
        IF fast THEN
            d_dp := a_dp[di];
            d_dpo := a_dpo[di];
            c_cp := a_cp[ci];
            c_cpo := a_cpo[ci];
            IF p_kinds[i] = 'single' THEN
                d_dpo := d_dpo + p_amounts[i];
                c_cpo := c_cpo + p_amounts[i];
            ELSE
                d_dp := d_dp + p_amounts[i];
                c_cp := c_cp + p_amounts[i];
            END IF;
            -- ledger_account_ok, for the debit side and the credit side
            fast := (a_issuance[di] OR a_cpo[di] - d_dpo - d_dp >= 0)
                AND greatest(d_dp, d_dpo, a_cp[di], a_cpo[di]) <= p_max
                AND greatest(a_dp[ci], a_dpo[ci], c_cp, c_cpo) <= p_max;
        END IF;
        IF fast THEN
            a_dp[di] := d_dp;
            a_dpo[di] := d_dpo;
            a_cp[ci] := c_cp;
            a_cpo[ci] := c_cpo;
            r_id := r_id || p_ids[i];
            r_seq := r_seq || nextval('ledger_journal_seq');
            r_kind := r_kind || p_kinds[i];
            r_d := r_d || a_id[di];
            r_c := r_c || a_id[ci];
            r_amount := r_amount || p_amounts[i];
            r_expires := r_expires || (p_now + p_timeouts[i]);
            r_dba := r_dba || (a_cpo[di] - a_dpo[di]);
            r_dav := r_dav || (a_cpo[di] - a_dpo[di] - a_dp[di]);
            r_cba := r_cba || (a_cpo[ci] - a_dpo[ci]);
            r_cav := r_cav || (a_cpo[ci] - a_dpo[ci] - a_dp[ci]);
            seen := seen || p_ids[i];
            CONTINUE;
        END IF;
        RETURN QUERY SELECT * FROM ledger_flush_each(r_id, r_seq, r_kind, r_d, r_c,
            r_amount, r_expires, r_dba, r_dav, r_cba, r_cav, p_now,
            a_id, a_dp, a_dpo, a_cp, a_cpo);
        r_id := '{}'; r_seq := '{}'; r_kind := '{}'; r_d := '{}'; r_c := '{}';
        r_amount := '{}'; r_expires := '{}'; r_dba := '{}'; r_dav := '{}'; r_cba := '{}';
        r_cav := '{}';
        error_class := NULL;
        error_message := NULL;
        error_detail := NULL;
        BEGIN
            IF p_kinds[i] IN ('single', 'pending') THEN
                t := ledger_apply_simple(0, p_ids[i], p_kinds[i], p_debits[i], p_credits[i],
                                         p_amounts[i], p_timeouts[i], p_now, p_max);
            ELSE
                t := ledger_apply_resolve(0, p_ids[i], p_kinds[i], p_pending_ids[i],
                                          p_amounts[i], p_now, p_max);
            END IF;
        EXCEPTION WHEN raise_exception THEN
            GET STACKED DIAGNOSTICS error_class = PG_EXCEPTION_HINT,
                error_message = MESSAGE_TEXT, error_detail = PG_EXCEPTION_DETAIL;
            t := NULL;
        END;
        seen := seen || p_ids[i];
        -- the transfer alone may have moved any locked account: read them again
        SELECT array_agg(x.debits_pending_tokens ORDER BY x.id),
            array_agg(x.debits_posted_tokens ORDER BY x.id),
            array_agg(x.credits_pending_tokens ORDER BY x.id),
            array_agg(x.credits_posted_tokens ORDER BY x.id)
        INTO a_dp, a_dpo, a_cp, a_cpo FROM ledger_accounts x WHERE x.id = ANY(a_id);
        id := t.id;
        seq := t.seq;
        kind := t.kind;
        debit_account_id := t.debit_account_id;
        credit_account_id := t.credit_account_id;
        amount_tokens := t.amount_tokens;
        pending_id := t.pending_id;
        period_id := t.period_id;
        created_at_us := t.created_at_us;
        hash := t.hash;
        expires_at_us := t.expires_at_us;
        debit_balance_after_tokens := t.debit_balance_after_tokens;
        debit_available_after_tokens := t.debit_available_after_tokens;
        credit_balance_after_tokens := t.credit_balance_after_tokens;
        credit_available_after_tokens := t.credit_available_after_tokens;
        RETURN NEXT;
    END LOOP;
    RETURN QUERY SELECT * FROM ledger_flush_each(r_id, r_seq, r_kind, r_d, r_c, r_amount,
        r_expires, r_dba, r_dav, r_cba, r_cav, p_now, a_id, a_dp, a_dpo, a_cp, a_cpo);
END $$;

-- v1's counters writers were SQL functions, and ledger_store_pair joined a VALUES list
-- to ledger_accounts: PostgreSQL planned that UPDATE again at every call (a SQL
-- function keeps no plan) and chose a hash join over a scan of every account, so a
-- transfer's cost grew with the number of wallets. Here each account is updated by its
-- key, in PL/pgSQL, which keeps the plans for the session.
CREATE OR REPLACE FUNCTION ledger_store_counters(a ledger_accounts) RETURNS void
LANGUAGE plpgsql AS $$
BEGIN
    UPDATE ledger_accounts SET
        debits_pending_tokens = a.debits_pending_tokens,
        debits_posted_tokens = a.debits_posted_tokens,
        credits_pending_tokens = a.credits_pending_tokens,
        credits_posted_tokens = a.credits_posted_tokens
    WHERE id = a.id;
END $$;

CREATE OR REPLACE FUNCTION ledger_store_pair(d ledger_accounts, c ledger_accounts) RETURNS void
LANGUAGE plpgsql AS $$
BEGIN
    PERFORM ledger_store_counters(d);
    PERFORM ledger_store_counters(c);
END $$;
