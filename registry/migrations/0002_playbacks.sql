-- How each playback on a cell ended, as the cell reported it: the field
-- results per version and cell. A cell names a playback by its start time
-- (its clock, consistent per cell), so a report sent again is kept once.
CREATE TABLE playbacks (
    cell             TEXT    NOT NULL,
    started_unix_ms  INTEGER NOT NULL,
    model            TEXT    NOT NULL,
    version          INTEGER NOT NULL,
    steps            INTEGER NOT NULL,
    duration_ms      INTEGER NOT NULL,
    -- Eq. 3 ended it (the cell's "done"); anything else stopped short.
    reached_goal     INTEGER NOT NULL CHECK (reached_goal IN (0, 1)),
    stop_kind        TEXT    NOT NULL,
    stop_reason      TEXT    NOT NULL,
    -- Known on a simulated cell only.
    true_error_mm    REAL,
    corrected        INTEGER NOT NULL CHECK (corrected IN (0, 1)),
    recorded_unix_ms INTEGER NOT NULL,
    PRIMARY KEY (cell, started_unix_ms)
);

CREATE INDEX playbacks_by_version ON playbacks (model, version, cell);
