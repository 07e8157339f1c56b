-- Demonstrations received from cells. Frame data lives in one file per
-- episode beside the database (episodes/CELL/EPISODE.records, the spool's
-- framed records byte for byte); this table says how much of each file is
-- committed. A file may be longer than committed_bytes after a crash between
-- writing it and committing here: the store truncates it back on next use.
CREATE TABLE episodes (
    cell              TEXT    NOT NULL,
    episode           INTEGER NOT NULL,
    -- From the Start record (index 0); NULL until it has arrived.
    task              TEXT,
    operator          TEXT,
    image_width       INTEGER,
    image_height      INTEGER,
    started_unix_ms   INTEGER,
    -- Records stored from index 0 without a gap, and their bytes in the file.
    committed_records INTEGER NOT NULL DEFAULT 0,
    committed_bytes   INTEGER NOT NULL DEFAULT 0,
    -- From the End record; NULL while the episode is open.
    steps             INTEGER,
    duration_ns       INTEGER,
    -- Set when every record is stored and the cell's digest matched.
    digest            TEXT,
    complete          INTEGER NOT NULL DEFAULT 0,
    first_seen_unix_ms INTEGER NOT NULL,
    completed_unix_ms INTEGER,
    PRIMARY KEY (cell, episode)
);

CREATE INDEX episodes_by_task ON episodes (cell, task, complete);
