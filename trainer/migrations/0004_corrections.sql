-- Corrections: episodes an operator recorded by taking over a playback that
-- stopped short (see the edge's takeover). From the Start record, like the
-- task; stores written before this migration hold demonstrations only.
ALTER TABLE episodes ADD COLUMN kind TEXT NOT NULL DEFAULT 'demonstration'
    CHECK (kind IN ('demonstration', 'correction'));
-- For a correction: what it corrects, in words ("push@3 (no progress)").
ALTER TABLE episodes ADD COLUMN corrects TEXT;
