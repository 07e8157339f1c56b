-- Publication of succeeded jobs' models into the registry (see
-- trainer/src/publish.rs). A job that succeeded while the trainer published
-- models is 'pending' from the statement that records its success until the
-- registry has registered it ('registered') or refused it too often
-- ('refused'); NULL means not to be published (publication was off).
ALTER TABLE jobs ADD COLUMN publication TEXT
    CHECK (publication IN ('pending', 'registered', 'refused'));
-- Attempts made, of which the registry refused this many (transport
-- failures are retried without limit; refusals up to a limit).
ALTER TABLE jobs ADD COLUMN publish_attempts INTEGER NOT NULL DEFAULT 0;
ALTER TABLE jobs ADD COLUMN publish_refusals INTEGER NOT NULL DEFAULT 0;
-- Why the latest attempt failed.
ALTER TABLE jobs ADD COLUMN publish_error TEXT;
-- The version the registry gave it, once 'registered'.
ALTER TABLE jobs ADD COLUMN published_model TEXT;
ALTER TABLE jobs ADD COLUMN published_version INTEGER;

CREATE INDEX jobs_by_publication ON jobs (publication, id);
