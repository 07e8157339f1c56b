-- Retakes: episodes an operator taught again from the start a playback
-- failed from (see the edge's takeover). SQLite cannot change a column's
-- CHECK, so the kind moves to a new column that allows them, and the new
-- column takes the old one's name.
ALTER TABLE episodes ADD COLUMN kind_with_retakes TEXT NOT NULL DEFAULT 'demonstration'
    CHECK (kind_with_retakes IN ('demonstration', 'correction', 'retake'));
UPDATE episodes SET kind_with_retakes = kind;
ALTER TABLE episodes DROP COLUMN kind;
ALTER TABLE episodes RENAME COLUMN kind_with_retakes TO kind;
