-- GET /policies: the distinct (policy_id, env_id) pairs from an index instead of a scan of
-- every certificate.
CREATE INDEX certificates_policy_env ON certificates (policy_id, env_id);
