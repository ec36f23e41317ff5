-- Transfers: single, pending, post, void; batches; concurrent callers' transfers in one call.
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

-- One journal row; NULL when a concurrent writer committed the same id first.
CREATE OR REPLACE FUNCTION ledger_insert_transfer(
    p_id text, p_kind text, d ledger_accounts, c ledger_accounts, p_amount bigint,
    p_pending_id text, p_period_id text, p_now bigint, p_expires bigint
) RETURNS ledger_transfers LANGUAGE plpgsql AS $$
DECLARE
    r ledger_transfers;
    s bigint := nextval('ledger_journal_seq');
    dba bigint := d.credits_posted_tokens - d.debits_posted_tokens;
    cba bigint := c.credits_posted_tokens - c.debits_posted_tokens;
BEGIN
    INSERT INTO ledger_transfers (id, seq, tx_id, kind, debit_account_id, credit_account_id,
        amount_tokens, pending_id, period_id, created_at_us, expires_at_us,
        debit_balance_after_tokens, debit_available_after_tokens,
        credit_balance_after_tokens, credit_available_after_tokens, hash)
    VALUES (p_id, s, ledger_tx_id(), p_kind, d.id, c.id, p_amount, p_pending_id, p_period_id,
        p_now, p_expires, dba, dba - d.debits_pending_tokens, cba, cba - c.debits_pending_tokens,
        ledger_transfer_hash(s, p_id, p_kind, d.id, c.id, p_amount, p_pending_id, p_period_id,
            p_now, p_expires, dba, dba - d.debits_pending_tokens, cba,
            cba - c.debits_pending_tokens))
    ON CONFLICT (id) DO NOTHING
    RETURNING * INTO r;
    RETURN r;
END $$;

-- A replay: the stored transfer if the body is the same, else a conflict naming the
-- first field that differs (ledger.transfers.BODY_FIELDS).
CREATE OR REPLACE FUNCTION ledger_check_replay(
    t ledger_transfers, p_kind text, p_debit_id int, p_credit_id int, p_amount bigint,
    p_pending_id text, p_timeout bigint, p_index int
) RETURNS ledger_transfers LANGUAGE plpgsql AS $$
DECLARE
    field text;
BEGIN
    field := CASE
        WHEN t.kind IS DISTINCT FROM p_kind THEN 'kind'
        WHEN t.debit_account_id IS DISTINCT FROM p_debit_id THEN 'debit_account'
        WHEN t.credit_account_id IS DISTINCT FROM p_credit_id THEN 'credit_account'
        WHEN t.amount_tokens IS DISTINCT FROM p_amount THEN 'amount_tokens'
        WHEN t.pending_id IS DISTINCT FROM p_pending_id THEN 'pending_id'
        WHEN (t.expires_at_us - t.created_at_us) IS DISTINCT FROM p_timeout THEN 'timeout_us'
    END;
    IF field IS NOT NULL THEN
        PERFORM ledger_fail('IdempotencyConflict', format(
            'transfer %s exists with another %s', t.id, field), field, p_index);
    END IF;
    RETURN t;
END $$;

CREATE OR REPLACE FUNCTION ledger_apply_simple(
    p_index int, p_id text, p_kind text, p_debit text, p_credit text, p_amount bigint,
    p_timeout bigint, p_now bigint, p_max bigint
) RETURNS ledger_transfers LANGUAGE plpgsql AS $$
DECLARE
    t ledger_transfers;
    a ledger_accounts;
    d ledger_accounts;
    c ledger_accounts;
    missing text;
    s bigint;
    dba bigint;
    cba bigint;
BEGIN
    SELECT * INTO t FROM ledger_transfers WHERE id = p_id;
    IF FOUND THEN
        RETURN ledger_check_replay(t, p_kind,
            (SELECT id FROM ledger_accounts WHERE code = p_debit),
            (SELECT id FROM ledger_accounts WHERE code = p_credit),
            p_amount, NULL, p_timeout, p_index);
    END IF;
    FOR a IN SELECT * FROM ledger_accounts WHERE code IN (p_debit, p_credit)
             ORDER BY id FOR UPDATE LOOP
        IF a.code = p_debit THEN
            d := a;
        ELSE
            c := a;
        END IF;
    END LOOP;
    IF d.id IS NULL OR c.id IS NULL THEN
        SELECT string_agg(x, ', ' ORDER BY x COLLATE "C") INTO missing
        FROM unnest(ARRAY[p_debit, p_credit]) AS x
        WHERE NOT EXISTS (SELECT 1 FROM ledger_accounts WHERE code = x);
        PERFORM ledger_fail('NotFound', 'unknown account(s): ' || missing, NULL, p_index);
    END IF;
    IF p_kind = 'single' THEN
        d.debits_posted_tokens := d.debits_posted_tokens + p_amount;
        c.credits_posted_tokens := c.credits_posted_tokens + p_amount;
    ELSE
        d.debits_pending_tokens := d.debits_pending_tokens + p_amount;
        c.credits_pending_tokens := c.credits_pending_tokens + p_amount;
    END IF;
    IF NOT ledger_account_ok(d, true, p_max) THEN
        PERFORM ledger_check_account(d, true, p_max, p_index);
    END IF;
    IF NOT ledger_account_ok(c, false, p_max) THEN
        PERFORM ledger_check_account(c, false, p_max, p_index);
    END IF;
    s := nextval('ledger_journal_seq');
    dba := d.credits_posted_tokens - d.debits_posted_tokens;
    cba := c.credits_posted_tokens - c.debits_posted_tokens;
    INSERT INTO ledger_transfers (id, seq, tx_id, kind, debit_account_id, credit_account_id,
        amount_tokens, pending_id, period_id, created_at_us, expires_at_us,
        debit_balance_after_tokens, debit_available_after_tokens,
        credit_balance_after_tokens, credit_available_after_tokens, hash)
    VALUES (p_id, s, ledger_tx_id(), p_kind, d.id, c.id, p_amount, NULL, NULL, p_now,
        p_now + p_timeout, dba, dba - d.debits_pending_tokens, cba,
        cba - c.debits_pending_tokens,
        ledger_transfer_hash(s, p_id, p_kind, d.id, c.id, p_amount, NULL, NULL, p_now,
            p_now + p_timeout, dba, dba - d.debits_pending_tokens, cba,
            cba - c.debits_pending_tokens))
    ON CONFLICT (id) DO NOTHING
    RETURNING * INTO t;
    IF t.id IS NULL THEN  -- the same id, committed meanwhile by another writer
        SELECT * INTO t FROM ledger_transfers WHERE id = p_id;
        RETURN ledger_check_replay(t, p_kind, d.id, c.id, p_amount, NULL, p_timeout, p_index);
    END IF;
    PERFORM ledger_store_pair(d, c);
    IF p_timeout IS NOT NULL THEN
        INSERT INTO ledger_pending_timeouts (pending_id, expires_at_us)
        VALUES (p_id, p_now + p_timeout);
    END IF;
    RETURN t;
END $$;

-- Release a pending transfer (post, void or expire) and write its resolution.
CREATE OR REPLACE FUNCTION ledger_resolve_locked(
    p_index int, p_id text, p_kind text, pend ledger_transfers, p_amount bigint,
    p_now bigint, p_max bigint
) RETURNS ledger_transfers LANGUAGE plpgsql AS $$
DECLARE
    t ledger_transfers;
    d ledger_accounts;
    c ledger_accounts;
BEGIN
    SELECT * INTO d FROM ledger_accounts WHERE id = pend.debit_account_id;
    SELECT * INTO c FROM ledger_accounts WHERE id = pend.credit_account_id;
    d.debits_pending_tokens := d.debits_pending_tokens - pend.amount_tokens;
    c.credits_pending_tokens := c.credits_pending_tokens - pend.amount_tokens;
    IF p_kind = 'post' THEN
        d.debits_posted_tokens := d.debits_posted_tokens + p_amount;
        c.credits_posted_tokens := c.credits_posted_tokens + p_amount;
    END IF;
    IF NOT ledger_account_ok(d, true, p_max) THEN
        PERFORM ledger_check_account(d, true, p_max, p_index);
    END IF;
    IF NOT ledger_account_ok(c, false, p_max) THEN
        PERFORM ledger_check_account(c, false, p_max, p_index);
    END IF;
    t := ledger_insert_transfer(p_id, p_kind, d, c, p_amount, pend.id, NULL, p_now, NULL);
    IF t.id IS NULL THEN
        SELECT * INTO t FROM ledger_transfers WHERE id = p_id;
        RETURN ledger_check_replay(t, p_kind, d.id, c.id, p_amount, pend.id, NULL, p_index);
    END IF;
    PERFORM ledger_store_pair(d, c);
    IF pend.expires_at_us IS NOT NULL THEN
        DELETE FROM ledger_pending_timeouts WHERE pending_id = pend.id;
    END IF;
    RETURN t;
END $$;

CREATE OR REPLACE FUNCTION ledger_apply_resolve(
    p_index int, p_id text, p_kind text, p_pending_id text, p_amount bigint, p_now bigint,
    p_max bigint
) RETURNS ledger_transfers LANGUAGE plpgsql AS $$
DECLARE
    t ledger_transfers;
    pend ledger_transfers;
    amount bigint;
    resolution text;
BEGIN
    SELECT * INTO pend FROM ledger_transfers WHERE id = p_pending_id;
    SELECT * INTO t FROM ledger_transfers WHERE id = p_id;
    IF t.id IS NOT NULL THEN
        RETURN ledger_check_replay(t, p_kind, t.debit_account_id, t.credit_account_id,
            coalesce(p_amount, pend.amount_tokens), p_pending_id, NULL, p_index);
    END IF;
    IF pend.id IS NULL THEN
        PERFORM ledger_fail('NotFound', 'unknown pending transfer ' || p_pending_id, NULL,
                            p_index);
    END IF;
    IF pend.period_id IS NOT NULL THEN
        PERFORM ledger_fail('InvalidInput', p_pending_id
            || ' is a toll: it is settled by its period', NULL, p_index);
    END IF;
    IF pend.kind <> 'pending' THEN
        PERFORM ledger_fail('NotFound', format('transfer %s is not a pending transfer',
            p_pending_id), NULL, p_index);
    END IF;
    PERFORM 1 FROM ledger_accounts
    WHERE id IN (pend.debit_account_id, pend.credit_account_id) ORDER BY id FOR UPDATE;
    SELECT kind INTO resolution FROM ledger_transfers WHERE pending_id = p_pending_id;
    IF resolution = 'expire' THEN
        PERFORM ledger_fail('PendingExpired', format('pending transfer %s expired',
            p_pending_id), NULL, p_index);
    ELSIF resolution IS NOT NULL THEN
        PERFORM ledger_fail('AlreadyResolved', format(
            'pending transfer %s was resolved before', p_pending_id), NULL, p_index);
    END IF;
    IF pend.expires_at_us IS NOT NULL AND p_now >= pend.expires_at_us THEN
        PERFORM ledger_fail('PendingExpired', format('pending transfer %s expired at %s us',
            p_pending_id, pend.expires_at_us), NULL, p_index);
    END IF;
    amount := coalesce(p_amount, pend.amount_tokens);
    IF amount > pend.amount_tokens THEN
        PERFORM ledger_fail('InvalidInput', format(
            'cannot post %s tokens of a %s-token pending', amount, pend.amount_tokens),
            NULL, p_index);
    END IF;
    RETURN ledger_resolve_locked(p_index, p_id, p_kind, pend, amount, p_now, p_max);
END $$;

-- A linked batch, all or nothing (one transfer is a batch of one). Every account the
-- batch names is locked first, in id order, so two batches never deadlock.
CREATE OR REPLACE FUNCTION ledger_apply_transfers(
    p_ids text[], p_kinds text[], p_debits text[], p_credits text[], p_amounts bigint[],
    p_pending_ids text[], p_timeouts bigint[], p_now bigint, p_max bigint
) RETURNS SETOF ledger_transfers LANGUAGE plpgsql AS $$
DECLARE
    i int;
BEGIN
    -- (a batch of one locks its two accounts itself, in id order too)
    PERFORM 1 FROM ledger_accounts
    WHERE cardinality(p_ids) > 1 AND code = ANY(p_debits || p_credits)
       OR cardinality(p_ids) > 1
          AND id IN (SELECT debit_account_id FROM ledger_transfers WHERE id = ANY(p_pending_ids)
                 UNION ALL
                 SELECT credit_account_id FROM ledger_transfers WHERE id = ANY(p_pending_ids))
    ORDER BY id FOR UPDATE;
    FOR i IN 1 .. coalesce(array_length(p_ids, 1), 0) LOOP
        IF p_kinds[i] IN ('single', 'pending') THEN
            RETURN NEXT ledger_apply_simple(i - 1, p_ids[i], p_kinds[i], p_debits[i],
                p_credits[i], p_amounts[i], p_timeouts[i], p_now, p_max);
        ELSE
            RETURN NEXT ledger_apply_resolve(i - 1, p_ids[i], p_kinds[i], p_pending_ids[i],
                p_amounts[i], p_now, p_max);
        END IF;
    END LOOP;
END $$;

-- One transfer without arrays (what Ledger.transfer, create_pending, post_pending and
-- void_pending call): the same functions as a batch of one, fewer values to adapt.
CREATE OR REPLACE FUNCTION ledger_apply_one(
    p_id text, p_kind text, p_debit text, p_credit text, p_amount bigint,
    p_pending_id text, p_timeout bigint, p_now bigint, p_max bigint
) RETURNS SETOF ledger_transfers LANGUAGE plpgsql AS $$
BEGIN
    IF p_kind IN ('single', 'pending') THEN
        RETURN NEXT ledger_apply_simple(0, p_id, p_kind, p_debit, p_credit, p_amount,
                                        p_timeout, p_now, p_max);
    ELSE
        RETURN NEXT ledger_apply_resolve(0, p_id, p_kind, p_pending_id, p_amount, p_now,
                                         p_max);
    END IF;
END $$;

-- Independent transfers in one call (migration 0013): what the ledger's client does
-- with the single transfers that its callers make at the same moment (group commit,
-- as TigerBeetle's clients batch their concurrent requests). Unlike a linked batch
-- (ledger_apply_transfers), each transfer stands alone: one that fails is answered its
-- error and the others still apply, in order, as if each had been its own call. Every
-- account the call names is locked first, in id order, so two calls never deadlock.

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
