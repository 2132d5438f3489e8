-- The registry index: one counter row per model name, immutable version rows, aliases, and one row whose
-- generation every write transaction bumps (what lets a replica cache reference resolutions).
CREATE TABLE models (
    name TEXT PRIMARY KEY,
    last_version INTEGER NOT NULL CHECK (last_version >= 0),
    created_at DOUBLE PRECISION NOT NULL,
    updated_at DOUBLE PRECISION NOT NULL
);

CREATE TABLE versions (
    name TEXT NOT NULL REFERENCES models (name),
    version INTEGER NOT NULL CHECK (version >= 1),
    weights_sha256 TEXT NOT NULL CHECK (weights_sha256 ~ '^[0-9a-f]{64}$'),
    manifest_sha256 TEXT NOT NULL CHECK (manifest_sha256 ~ '^[0-9a-f]{64}$'),
    weights_size BIGINT NOT NULL CHECK (weights_size >= 0),
    created_at DOUBLE PRECISION NOT NULL,
    tags JSONB NOT NULL DEFAULT '{}',
    metrics JSONB NOT NULL DEFAULT '{}',
    PRIMARY KEY (name, version)
);

CREATE INDEX versions_content ON versions (name, weights_sha256, manifest_sha256);

CREATE TABLE aliases (
    name TEXT NOT NULL,
    alias TEXT NOT NULL,
    version INTEGER NOT NULL,
    updated_at DOUBLE PRECISION NOT NULL,
    PRIMARY KEY (name, alias),
    FOREIGN KEY (name, version) REFERENCES versions (name, version)
);

CREATE TABLE registry_state (
    id BOOLEAN PRIMARY KEY DEFAULT TRUE CHECK (id),
    generation BIGINT NOT NULL
);

INSERT INTO registry_state (id, generation) VALUES (TRUE, 0);
