-- The model registry (see registry/src/lib.rs). Times are ms since the Unix
-- epoch; IDs are vtp_proto::ids text; blobs are vtp_proto wire encodings
-- (tag + version + postcard), so a row written by other software is refused
-- by name, not misread.

-- A model: a name under which versions of one task are numbered.
CREATE TABLE models (
    name            TEXT    PRIMARY KEY,
    -- Every version of a model plays this task.
    task            TEXT    NOT NULL,
    created_unix_ms INTEGER NOT NULL,
    created_by      TEXT    NOT NULL
);

-- Content-addressed artifact files beside the database.
CREATE TABLE artifacts (
    -- blake3 of the bytes, lowercase hex.
    hash            TEXT    PRIMARY KEY,
    bytes           INTEGER NOT NULL,
    -- Relative to the data directory: artifacts/ab/abcdef....vtpm.
    location        TEXT    NOT NULL,
    -- SignedArtifactHash ("VSAH") by the registry's key.
    signature       BLOB    NOT NULL,
    stored_unix_ms  INTEGER NOT NULL
);

CREATE TABLE versions (
    model           TEXT    NOT NULL REFERENCES models (name),
    -- 1, 2, ... per model, never reused (no version is ever deleted).
    version         INTEGER NOT NULL CHECK (version >= 1),
    artifact        TEXT    NOT NULL REFERENCES artifacts (hash),
    -- Lineage ("VLIN").
    lineage         BLOB    NOT NULL,
    created_unix_ms INTEGER NOT NULL,
    created_by      TEXT    NOT NULL,
    PRIMARY KEY (model, version)
);

CREATE TABLE cells (
    id                 TEXT    PRIMARY KEY,
    -- Its liveliness token is present.
    online             INTEGER NOT NULL CHECK (online IN (0, 1)),
    last_seen_unix_ms  INTEGER NOT NULL,
    -- issued_unix_ms of the newest order signed for it: the next one is
    -- later, so the edge's replay guard can refuse anything older.
    last_order_unix_ms INTEGER NOT NULL DEFAULT 0
);

-- Rollouts and rollbacks (a rollback is a rollout of kind 'rollback').
CREATE TABLE rollouts (
    -- AUTOINCREMENT: a rollout number is never reused.
    id               INTEGER PRIMARY KEY AUTOINCREMENT,
    kind             TEXT    NOT NULL CHECK (kind IN ('rollout', 'rollback')),
    -- The version for every cell; NULL for a rollback to mixed versions.
    target_model     TEXT,
    target_version   INTEGER,
    strategy         TEXT    NOT NULL CHECK (strategy IN ('single', 'list', 'canary')),
    canary           TEXT,
    state            TEXT    NOT NULL
        CHECK (state IN ('active', 'reverting', 'succeeded', 'aborted')),
    requested_by     TEXT    NOT NULL,
    created_unix_ms  INTEGER NOT NULL,
    finished_unix_ms INTEGER,
    -- Why it was aborted.
    reason           TEXT,
    -- For the rollback of a whole rollout: that rollout.
    undoes           INTEGER REFERENCES rollouts (id)
);

CREATE TABLE rollout_cells (
    rollout          INTEGER NOT NULL REFERENCES rollouts (id),
    cell             TEXT    NOT NULL REFERENCES cells (id),
    -- Order in which cells are told: the canary is 0.
    position         INTEGER NOT NULL,
    target_model     TEXT    NOT NULL,
    target_version   INTEGER NOT NULL,
    -- What the cell ran when the rollout started: where a revert goes.
    previous_model   TEXT,
    previous_version INTEGER,
    state            TEXT    NOT NULL CHECK (state IN ('pending', 'ordered', 'activated',
        'health_check_failed', 'refused', 'skipped', 'revert_pending', 'reverting',
        'reverted', 'revert_failed', 'no_previous')),
    reason           TEXT,
    updated_unix_ms  INTEGER NOT NULL,
    -- 1 while the rollout is active or reverting, NULL after: the unique
    -- index lets at most one rollout hold a cell, whoever races.
    holds            INTEGER CHECK (holds = 1),
    PRIMARY KEY (rollout, cell)
);

CREATE UNIQUE INDEX one_rollout_holds_a_cell ON rollout_cells (cell) WHERE holds = 1;

-- Every deployment order signed, and what became of it: what ran where.
CREATE TABLE deployments (
    id              INTEGER PRIMARY KEY AUTOINCREMENT,
    cell            TEXT    NOT NULL REFERENCES cells (id),
    model           TEXT    NOT NULL,
    version         INTEGER NOT NULL,
    rollout         INTEGER NOT NULL REFERENCES rollouts (id),
    nonce           BLOB    NOT NULL,
    -- The order's issued_unix_ms.
    ordered_unix_ms INTEGER NOT NULL,
    state           TEXT    NOT NULL CHECK (state IN ('ordered', 'activated',
        'health_check_failed', 'refused', 'superseded')),
    -- When it entered `state`; for 'activated' the cell's report time.
    since_unix_ms   INTEGER NOT NULL,
    reason          TEXT
);

CREATE INDEX deployments_by_cell ON deployments (cell, state, since_unix_ms);
CREATE INDEX deployments_by_order ON deployments (rollout, cell, model, version);

-- The append-only audit history of every change and who asked for it.
CREATE TABLE audit (
    id         INTEGER PRIMARY KEY AUTOINCREMENT,
    at_unix_ms INTEGER NOT NULL,
    actor      TEXT    NOT NULL,
    action     TEXT    NOT NULL,
    subject    TEXT    NOT NULL,
    detail     TEXT    NOT NULL
);

CREATE TRIGGER audit_rows_are_never_changed BEFORE UPDATE ON audit
BEGIN
    SELECT RAISE(ABORT, 'the audit history is append-only');
END;

CREATE TRIGGER audit_rows_are_never_deleted BEFORE DELETE ON audit
BEGIN
    SELECT RAISE(ABORT, 'the audit history is append-only');
END;
