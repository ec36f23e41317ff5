-- Version 1, part 2: client transfers (single, pending, post, void) and linked batches.
-- See 01_journal.sql for what holds across the set.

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
