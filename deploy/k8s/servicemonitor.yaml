# Prometheus Operator: scrape the API replicas (port http) and the workers (port metrics)
# at /metrics. /metrics is public unless a SECRET:metrics token is configured; then add a
# bearerTokenSecret to each endpoint, and mount the token Secret into the workers too with
# RISKCERT_TOKEN_FILE (a worker's /metrics needs the token only when it has the file).
apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: riskcert
  namespace: riskcert
  labels:
    app.kubernetes.io/part-of: riskcert
spec:
  selector:
    matchLabels:
      app.kubernetes.io/part-of: riskcert
  endpoints:
    - port: http
      path: /metrics
      interval: 30s
    - port: metrics
      path: /metrics
      interval: 30s
