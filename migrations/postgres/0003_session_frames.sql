-- Frames a session has tracked since it was created, written with each
-- checkpoint, so that a session listed while only stored reports them.
-- Sessions checkpointed before this migration read as 0 until their next
-- checkpoint.
ALTER TABLE sessions ADD COLUMN frames BIGINT;
