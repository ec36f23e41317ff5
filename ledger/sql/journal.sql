-- The journal: errors, hashes, charges, accounts' counters, the seal, the version of the set.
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

CREATE SEQUENCE IF NOT EXISTS ledger_journal_seq OWNED BY ledger_transfers.seq;

SELECT setval('ledger_journal_seq', greatest(m, 1), m > 0)
FROM (
    SELECT greatest(
        (SELECT coalesce(max(seq), 0) FROM ledger_transfers),
        (SELECT coalesce(max(seq), 0) FROM ledger_assessments)
    ) AS m
) AS last_seq;

CREATE OR REPLACE FUNCTION ledger_fail(
    p_error text, p_message text, p_field text DEFAULT NULL, p_index int DEFAULT NULL
) RETURNS void LANGUAGE plpgsql AS $$
BEGIN
    RAISE EXCEPTION USING MESSAGE = p_message, HINT = p_error,
        DETAIL = 'field=' || coalesce(p_field, '') || ';index=' || coalesce(p_index::text, '');
END $$;

-- The hash functions are STABLE, not IMMUTABLE, only because concat_ws and convert_to
-- are: so the planner inlines them into the INSERTs (a call per row costs 20 us).
CREATE OR REPLACE FUNCTION ledger_f8(x float8) RETURNS text
LANGUAGE sql STABLE AS $$
    SELECT encode(float8send(x + 0.0::float8), 'hex')
$$;

CREATE OR REPLACE FUNCTION ledger_tx_id() RETURNS bigint
LANGUAGE sql VOLATILE AS $$
    SELECT pg_current_xact_id()::text::bigint
$$;

CREATE OR REPLACE FUNCTION ledger_transfer_hash(
    seq bigint, id text, kind text, debit_id int, credit_id int, amount bigint,
    pending_id text, period_id text, created_at_us bigint, expires_at_us bigint,
    debit_balance bigint, debit_available bigint, credit_balance bigint,
    credit_available bigint
) RETURNS text LANGUAGE sql STABLE AS $$
    SELECT encode(sha256(convert_to(concat_ws('|', 'T', seq, id, kind, debit_id, credit_id,
        amount, coalesce(pending_id, '~'), coalesce(period_id, '~'), created_at_us,
        coalesce(expires_at_us::text, '~'), debit_balance, debit_available, credit_balance,
        credit_available), 'UTF8')), 'hex')
$$;

CREATE OR REPLACE FUNCTION ledger_assessment_hash(
    seq bigint, period_id text, vehicle_id text, k int, global_cost float8,
    individual_cost float8, compliance float8, compliance_avg float8,
    compliance_probability float8, error float8, charge bigint, created_at_us bigint
) RETURNS text LANGUAGE sql STABLE AS $$
    SELECT encode(sha256(convert_to(concat_ws('|', 'A', seq, period_id, vehicle_id, k,
        ledger_f8(global_cost), ledger_f8(individual_cost), ledger_f8(compliance),
        ledger_f8(compliance_avg), ledger_f8(compliance_probability), ledger_f8(error),
        charge, created_at_us), 'UTF8')), 'hex')
$$;

CREATE OR REPLACE FUNCTION ledger_block_hash(
    prev_hash text, number bigint, row_count bigint, first_seq bigint, last_seq bigint,
    rows_digest text
) RETURNS text LANGUAGE sql STABLE AS $$
    SELECT encode(sha256(convert_to(concat_ws('|', prev_hash, 'B', number, row_count,
        first_seq, last_seq, rows_digest), 'UTF8')), 'hex')
$$;

-- ledger.rules.ChargeRule.charge_tokens, operation for operation (same IEEE results).
-- PostgreSQL raises on a float product that underflows to 0, where Python gives 0.
-- Such an underflow anywhere in fraction * deviation ** exponent makes Python's charge
-- 0 (the product is below 1e-283 and the toll at most 1e15), so it is answered 0 here
-- ("tiny"); and 1 + weight * cost is exactly 1 once weight * cost < 1e-43. Every operand
-- is made harmless first, so that no branch raises even when the planner folds
-- constants. One expression without FROM, so that the planner inlines it (a function
-- call per row costs 50 times more). Spelled out, with d the clamped deviation:
--   ln_p = exponent * ln(d);  tiny = ln_p < -700 or ln(fraction) + ln_p < -700
--   charge = floor(toll * min(fraction * d ** exponent * (1 + weight * cost), 1) + 1e-9)
CREATE OR REPLACE FUNCTION ledger_charge_tokens(
    toll bigint, charged bigint, compliance float8, individual_cost float8,
    fraction float8, exponent float8, weight float8
) RETURNS bigint LANGUAGE sql IMMUTABLE AS $$
    SELECT CASE WHEN least(greatest(1.0::float8 - compliance, 0.0::float8), 1.0::float8) = 0.0::float8 OR toll = 0 OR fraction = 0.0::float8
        OR ((CASE WHEN least(greatest(1.0::float8 - compliance, 0.0::float8), 1.0::float8) > 0.0::float8 THEN exponent * ln(least(greatest(1.0::float8 - compliance, 0.0::float8), 1.0::float8)) ELSE 0.0::float8 END) < -700.0::float8
            OR ln(CASE WHEN fraction > 0.0::float8 THEN fraction ELSE 1.0::float8 END) + (CASE WHEN least(greatest(1.0::float8 - compliance, 0.0::float8), 1.0::float8) > 0.0::float8 THEN exponent * ln(least(greatest(1.0::float8 - compliance, 0.0::float8), 1.0::float8)) ELSE 0.0::float8 END) < -700.0::float8)
    THEN 0::bigint
    ELSE greatest(0::bigint, least(
        floor(toll::float8 * least((CASE WHEN ((CASE WHEN least(greatest(1.0::float8 - compliance, 0.0::float8), 1.0::float8) > 0.0::float8 THEN exponent * ln(least(greatest(1.0::float8 - compliance, 0.0::float8), 1.0::float8)) ELSE 0.0::float8 END) < -700.0::float8
            OR ln(CASE WHEN fraction > 0.0::float8 THEN fraction ELSE 1.0::float8 END) + (CASE WHEN least(greatest(1.0::float8 - compliance, 0.0::float8), 1.0::float8) > 0.0::float8 THEN exponent * ln(least(greatest(1.0::float8 - compliance, 0.0::float8), 1.0::float8)) ELSE 0.0::float8 END) < -700.0::float8) OR fraction = 0.0::float8 THEN 1.0::float8 ELSE fraction END)
            * power((CASE WHEN ((CASE WHEN least(greatest(1.0::float8 - compliance, 0.0::float8), 1.0::float8) > 0.0::float8 THEN exponent * ln(least(greatest(1.0::float8 - compliance, 0.0::float8), 1.0::float8)) ELSE 0.0::float8 END) < -700.0::float8
            OR ln(CASE WHEN fraction > 0.0::float8 THEN fraction ELSE 1.0::float8 END) + (CASE WHEN least(greatest(1.0::float8 - compliance, 0.0::float8), 1.0::float8) > 0.0::float8 THEN exponent * ln(least(greatest(1.0::float8 - compliance, 0.0::float8), 1.0::float8)) ELSE 0.0::float8 END) < -700.0::float8) OR least(greatest(1.0::float8 - compliance, 0.0::float8), 1.0::float8) = 0.0::float8 THEN 1.0::float8 ELSE least(greatest(1.0::float8 - compliance, 0.0::float8), 1.0::float8) END), exponent)
            * (CASE WHEN weight > 0.0::float8 AND individual_cost > 0.0::float8
            AND ln(CASE WHEN weight > 0.0::float8 THEN weight ELSE 1.0::float8 END)
              + ln(CASE WHEN individual_cost > 0.0::float8 THEN individual_cost ELSE 1.0::float8 END)
              >= -100.0::float8
        THEN 1.0::float8 + weight * individual_cost ELSE 1.0::float8 END), 1.0::float8) + 1e-9::float8)::bigint,
        toll - charged))
    END
$$;

-- The no-overdraft rule (debit side only) and the counter ceiling, as postings.py:
-- ledger_account_ok is the test (an expression the planner inlines, so cheap to call
-- for every row), ledger_check_account raises the error when it fails.
CREATE OR REPLACE FUNCTION ledger_account_ok(a ledger_accounts, p_debit boolean, p_max bigint)
RETURNS boolean LANGUAGE sql IMMUTABLE AS $$
    SELECT NOT (p_debit AND a.kind <> 'issuance'
                AND a.credits_posted_tokens - a.debits_posted_tokens - a.debits_pending_tokens
                    < 0)
       AND greatest(a.debits_pending_tokens, a.debits_posted_tokens, a.credits_pending_tokens,
                    a.credits_posted_tokens) <= p_max
$$;

CREATE OR REPLACE FUNCTION ledger_check_account(
    a ledger_accounts, p_debit boolean, p_max bigint, p_index int
) RETURNS void LANGUAGE plpgsql AS $$
DECLARE
    available bigint := a.credits_posted_tokens - a.debits_posted_tokens
        - a.debits_pending_tokens;
BEGIN
    IF p_debit AND a.kind <> 'issuance' AND available < 0 THEN
        PERFORM ledger_fail('InsufficientFunds', format(
            'account %s would be overdrawn by %s tokens', a.code, -available), NULL, p_index);
    END IF;
    IF greatest(a.debits_pending_tokens, a.debits_posted_tokens, a.credits_pending_tokens,
                a.credits_posted_tokens) > p_max THEN
        PERFORM ledger_fail('CapacityExceeded', format(
            'account %s would exceed %s tokens', a.code, p_max), NULL, p_index);
    END IF;
END $$;

CREATE OR REPLACE FUNCTION ledger_store_pair(d ledger_accounts, c ledger_accounts) RETURNS void
LANGUAGE plpgsql AS $$
BEGIN
    PERFORM ledger_store_counters(d);
    PERFORM ledger_store_counters(c);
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

-- The sealer: one block over the rows of every finished, unsealed transaction.
-- Writers never wait for it; sealers wait for each other (an advisory lock). The
-- transactions still running at the seal (the snapshot's xip) are left for a later
-- block and listed in this one's pending_txs.
CREATE OR REPLACE FUNCTION ledger_seal(p_now bigint, p_max_rows int)
RETURNS SETOF ledger_blocks LANGUAGE plpgsql AS $$
#variable_conflict use_column
DECLARE
    head ledger_chain_head;
    snap pg_snapshot;
    bound bigint;
    running bigint[];
    earlier bigint[];
    txs bigint[];
    seqs bigint[];
    hashes text[];
    b ledger_blocks;
BEGIN
    PERFORM pg_advisory_xact_lock('ledger_blocks'::regclass::oid::bigint);
    SELECT * INTO head FROM ledger_chain_head WHERE id = 1;
    IF NOT FOUND THEN
        PERFORM ledger_fail('NotFound', 'the ledger is not set up: run setup() first');
    END IF;
    -- every transaction below xmax and not in xip has committed or rolled back, and
    -- this statement's successors see all of those that committed
    snap := pg_current_snapshot();
    bound := pg_snapshot_xmax(snap)::text::bigint;
    running := ARRAY(SELECT x::text::bigint FROM pg_snapshot_xip(snap) AS x);
    earlier := string_to_array(head.pending_txs, ',')::bigint[];
    SELECT array_agg(tx_id ORDER BY tx_id, seq), array_agg(seq ORDER BY tx_id, seq),
        array_agg(hash ORDER BY tx_id, seq)
    INTO txs, seqs, hashes
    FROM (
        SELECT tx_id, seq, hash FROM ledger_transfers
        WHERE ((tx_id >= head.tx_to AND tx_id < bound) OR tx_id = ANY(earlier))
          AND NOT tx_id = ANY(running)
        UNION ALL
        SELECT tx_id, seq, hash FROM ledger_assessments
        WHERE ((tx_id >= head.tx_to AND tx_id < bound) OR tx_id = ANY(earlier))
          AND NOT tx_id = ANY(running)
    ) AS r;
    IF txs IS NULL THEN
        RETURN;
    END IF;
    IF cardinality(txs) > p_max_rows THEN
        bound := greatest(txs[p_max_rows + 1], txs[1] + 1, head.tx_to);
    END IF;
    SELECT count(*), min(u.s), max(u.s),
        encode(sha256(convert_to(string_agg(u.h, '' ORDER BY u.s), 'UTF8')), 'hex')
    INTO b.row_count, b.first_seq, b.last_seq, b.rows_digest
    FROM unnest(txs, seqs, hashes) AS u(t, s, h)
    WHERE u.t < bound;
    b.number := head.block + 1;
    b.tx_from := head.tx_to;
    b.tx_to := bound;
    b.pending_txs := array_to_string(ARRAY(
        SELECT x FROM unnest(running) AS x WHERE x < bound ORDER BY x), ',');
    b.sealed_at_us := p_now;
    b.prev_hash := head.hash;
    b.hash := ledger_block_hash(head.hash, b.number, b.row_count, b.first_seq, b.last_seq,
                                b.rows_digest);
    INSERT INTO ledger_blocks SELECT b.*;
    UPDATE ledger_chain_head
    SET block = b.number, tx_to = bound, pending_txs = b.pending_txs, hash = b.hash
    WHERE id = 1;
    RETURN NEXT b;
END $$;

CREATE OR REPLACE FUNCTION ledger_functions_version() RETURNS int
LANGUAGE sql IMMUTABLE AS $$ SELECT 7 $$;
