-- GET /policies: the distinct (policy_id, env_id) pairs from a covering index instead of a
-- scan of every certificate (0.16 s at 100,000 certificates, 5 ms with it).
CREATE INDEX certificates_policy_env ON certificates (policy_id, env_id);
