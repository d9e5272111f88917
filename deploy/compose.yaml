# riskcert scaled out on one host: PostgreSQL + one API (`serve --workers 0`) + two workers
# sharing one uploads volume. From the repository root:
#
#   umask 077; printf '%s:write\n%s:read\n' "$(openssl rand -hex 24)" "$(openssl rand -hex 24)" > deploy/tokens
#   export API_TOKENS="$(cat deploy/tokens)"                # the API's token file, below
#   export POSTGRES_PASSWORD="$(openssl rand -hex 24)"      # hex: no URL escaping needed
#   docker compose -f deploy/compose.yaml up -d --build
#   docker compose -f deploy/compose.yaml up -d --scale worker=4   # more workers
#
# Every riskcert setting comes from riskcert.env.example (copy and edit it; `environment:`
# below wins over it). Checked by tests/suite/deploy/ (services, volume, env, flags, probes);
# no container engine runs in CI.

name: riskcert

x-riskcert: &riskcert
  image: riskcert:0.1.0
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  env_file: riskcert.env.example
  restart: unless-stopped
  volumes:
    - uploads:/var/lib/riskcert
  depends_on:
    postgres:
      condition: service_healthy

services:
  postgres:
    image: postgres:16-bookworm
    environment:
      POSTGRES_USER: riskcert
      POSTGRES_DB: riskcert
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?export POSTGRES_PASSWORD (hex, e.g. openssl rand -hex 24)}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD", "pg_isready", "-U", "riskcert", "-d", "riskcert"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  api:
    <<: *riskcert
    command: ["serve", "--workers", "0"]
    environment:
      RISKCERT_BIND: 0.0.0.0:8080
      RISKCERT_DATA_DIR: /var/lib/riskcert
      RISKCERT_DATABASE_URL: postgres://riskcert:${POSTGRES_PASSWORD}@postgres:5432/riskcert
      RISKCERT_TOKEN_FILE: /run/secrets/riskcert_tokens
      RISKCERT_DRAIN: 5s
      RISKCERT_SHUTDOWN_GRACE: 10s
      # As the workers' (the API sizes each job's memory for it before the 202).
      RISKCERT_THREADS_PER_FIT: "1"
    secrets:
      # Written into the container for the image's user (10001), readable by it alone. A
      # `file:` secret would be bind-mounted with its owner and mode on the host, which that
      # user cannot read when it is the recipe's 0600 file of another uid.
      - source: riskcert_tokens
        uid: "10001"
        gid: "10001"
        mode: 0o400
    ports:
      - "8080:8080"
    # Longer than --drain + --shutdown-grace: SIGKILL only after the API has closed itself.
    stop_grace_period: 20s
    healthcheck:
      test: ["CMD", "curl", "--fail", "--silent", "--output", "/dev/null", "http://127.0.0.1:8080/livez"]
      interval: 10s
      timeout: 3s
      start_period: 30s
      retries: 3

  worker:
    <<: *riskcert
    command: ["worker"]
    environment:
      RISKCERT_DATA_DIR: /var/lib/riskcert
      RISKCERT_DATABASE_URL: postgres://riskcert:${POSTGRES_PASSWORD}@postgres:5432/riskcert
      RISKCERT_WORKER_LISTEN: 0.0.0.0:9091
      RISKCERT_CONCURRENT_FITS: "1"
      RISKCERT_THREADS_PER_FIT: "1"
      RISKCERT_LEASE: 30s
      RISKCERT_DRAIN: 5s
    deploy:
      replicas: 2
    # Longer than --drain: on SIGTERM a worker's fits stop at their next check and their jobs
    # go back to the queue; SIGKILL before that leaves them to expire with --lease instead.
    stop_grace_period: 30s
    depends_on:
      postgres:
        condition: service_healthy
      api:
        condition: service_healthy
    healthcheck:
      test: ["CMD", "curl", "--fail", "--silent", "--output", "/dev/null", "http://127.0.0.1:9091/livez"]
      interval: 10s
      timeout: 3s
      start_period: 30s
      retries: 3

volumes:
  # The data directory every process reads and writes: uploads/ and tmp/ (one filesystem, so
  # an upload's rename into uploads/ is atomic). A named volume is local to this host; for
  # several hosts use a shared filesystem (NFS) here and run the database elsewhere.
  uploads:
  pgdata:

secrets:
  riskcert_tokens:
    environment: API_TOKENS
