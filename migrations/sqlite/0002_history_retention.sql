-- When each history row was written (Unix milliseconds), for the retention
-- settings store.history_max_age_secs and store.history_max_bytes: the
-- writer deletes the oldest rows first. Rows from before this migration
-- count as the oldest.
ALTER TABLE track_history ADD COLUMN written_ms INTEGER NOT NULL DEFAULT 0;
CREATE INDEX track_history_by_age ON track_history (written_ms);
