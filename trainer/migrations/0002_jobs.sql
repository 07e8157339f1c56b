-- The training job queue, shared by every cell (see trainer/src/queue.rs).
-- Blobs hold vtp_proto wire encodings (tag + version + postcard), so a row
-- written by other software is refused by name, not misread.
CREATE TABLE jobs (
    -- AUTOINCREMENT: a job number is never reused, also not after the
    -- newest job is deleted by hand.
    id                  INTEGER PRIMARY KEY AUTOINCREMENT,
    -- Copies of the spec's cell and task, for fairness and filters.
    cell                TEXT    NOT NULL,
    task                TEXT    NOT NULL,
    -- JobSpec ("VJSP").
    spec                BLOB    NOT NULL,
    state               TEXT    NOT NULL
        CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    submitted_by        TEXT    NOT NULL,
    submitted_unix_ms   INTEGER NOT NULL,
    started_unix_ms     INTEGER,
    finished_unix_ms    INTEGER,
    -- Position of this job's latest start among all starts (1, 2, ...):
    -- the fairness rule orders cells by their latest start without
    -- depending on clock resolution.
    start_sequence      INTEGER,
    attempts            INTEGER NOT NULL DEFAULT 0,
    cancel_requested_by TEXT,
    error               TEXT,
    -- JobResult ("VJRE"), for a succeeded job.
    result              BLOB,
    -- Latest JobProgress ("VJPG").
    progress            BLOB
);

CREATE INDEX jobs_by_state ON jobs (state, cell, id);
CREATE INDEX jobs_by_cell ON jobs (cell, start_sequence);
