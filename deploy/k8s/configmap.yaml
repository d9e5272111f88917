# Settings shared by the API and the workers (the variables of deploy/riskcert.env.example),
# and the named gate policies. Per-process settings (bind, drain, listen) are in the
# Deployments.
apiVersion: v1
kind: ConfigMap
metadata:
  name: riskcert-env
  namespace: riskcert
  labels:
    app.kubernetes.io/part-of: riskcert
data:
  RISKCERT_DATA_DIR: /var/lib/riskcert
  RISKCERT_MAX_UPLOAD_BYTES: 1GiB
  RISKCERT_MAX_JOB_COST: "1e15"
  RISKCERT_MAX_JOB_MEMORY: 4GiB
  RISKCERT_LEASE: 30s
  # One thread per fit, in the workers (which run it) and the API (which sizes each job's
  # memory for it before the 202): without it a worker's lone fit takes every core of its node.
  RISKCERT_THREADS_PER_FIT: "1"
  RISKCERT_LOG: info
  RISKCERT_LOG_FORMAT: json
  RAYON_NUM_THREADS: "1"
---
apiVersion: v1
kind: ConfigMap
metadata:
  name: riskcert-gate-policies
  namespace: riskcert
  labels:
    app.kubernetes.io/part-of: riskcert
data:
  gate-policies.json: |
    {
      "policies": {
        "prod": {
          "description": "Promote to production: the value network's risk bound at the clip the team agreed on, under i.i.d. episodes, with at least 95 % confidence.",
          "metric": "value_risk.bound",
          "max": 0.05,
          "min_confidence": 0.95,
          "allow": [],
          "require": {"loss.clip": 500000, "sample_unit": "episode"},
          "env_id": {
            "Ant-v4": {
              "description": "Ant's deployments are costlier: a stricter target, the same trust. An override must be at least as strict as its policy: any submitter can label an upload Ant-v4.",
              "max": 0.04
            }
          }
        },
        "prod-ant": {
          "description": "Promote Ant to production: Ant's returns are heavy-tailed at this clip, so a looser target under its own name, which only Ant's pipeline asks for (as an env_id override of prod it would let any upload labelled Ant-v4 through).",
          "metric": "value_risk.bound",
          "max": 0.9,
          "min_confidence": 0.95,
          "allow": [],
          "require": {"loss.clip": 500000, "sample_unit": "episode"}
        },
        "failures": {
          "description": "Canary: at most 1 episode in 2 fails, with at least 97.5 % confidence.",
          "metric": "policy.failure_rate_upper_bound",
          "max": 0.5,
          "min_confidence": 0.975
        },
        "no-regression": {
          "description": "The candidate's expected return is not worse than the incumbent's by more than 25, with at least 95 % confidence. The incumbent is the one the gate names (?policy=no-regression&incumbent=CERTIFICATE_ID, the certificate of the policy deployed now), never the submitter's choice; \"incumbent\": [\"…\"] here would fix it.",
          "metric": "comparison.return_difference_lower_bound",
          "min": -25
        }
      }
    }
