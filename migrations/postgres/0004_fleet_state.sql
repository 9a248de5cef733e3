-- Each tenant's fleet fuser (docs/method.md §13), serialized, so that a
-- restart resumes the same fleet ids.
CREATE TABLE fleet_state (
    tenant     TEXT   NOT NULL PRIMARY KEY,
    state      TEXT   NOT NULL,  -- serde_json of the tenant's FleetFuser
    updated_ms BIGINT NOT NULL
);
