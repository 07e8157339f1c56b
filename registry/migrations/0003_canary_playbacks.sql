-- A canary rollout that releases the other cells only after the canary's
-- N successful playbacks of the new version (and is rolled back by itself
-- if the canary does worse with it than with the version it replaced).
-- NULL: the plain canary, released by the canary's activation.
ALTER TABLE rollouts ADD COLUMN canary_successes INTEGER CHECK (canary_successes >= 1);
