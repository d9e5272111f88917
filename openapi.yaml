# The riskcert service's HTTP API. `tests/suite/openapi.rs` checks that its paths are exactly
# the router's (`riskcert::api::ROUTES`), that every `$ref` resolves, and validates the
# service's responses against the schemas below.
openapi: "3.1.0"
info:
  title: "riskcert service"
  version: "0.1.0"
  summary: "PAC-Bayes risk certificates for reinforcement-learning policies, over HTTP"
  description: |
    Upload rollouts to `POST /jobs`; a worker fits the posteriors and writes a certificate
    (`GET /certificates/{id}`, schema `schemas/certificate.schema.json`). The gate routes turn
    a statement of a certificate into a pass/fail verdict for CI and for Flagger.

    A gate compares a **statement** — an upper bound (`value_risk.bound`,
    `value_risk.bound_raw`, `policy.failure_rate_upper_bound`, `policy.cvar_upper_bound`,
    `policy.return_upper_bound`, `comparison.failure_rate_difference_upper_bound`) with `max`,
    or a lower bound (`policy.return_lower_bound`,
    `comparison.return_difference_lower_bound`) with `min`; anything else (an estimate such as
    `value_risk.test`, a setting, an unknown path, a bound on the wrong side) is a 400. The
    gate's requirements travel with it: `min_confidence` (default 0.95), `allow` (assumptions
    accepted besides `iid_episodes`; a certificate that assumes `iid_transitions` is refused
    unless allowed) and `require` (settings of the certificate's resolved `config`). A
    certificate that does not meet a requirement is `inconclusive` with the reason, never
    `pass`. `policy=NAME` uses a named gate policy of the server's `--gate-policies` file
    instead (metric, target and requirements, per `env_id` if the file says so).

    Every error is `application/problem+json` (RFC 9457) with `type`
    (`urn:riskcert:problem:<slug>`), `title`, `status` and a precise `detail`. A 503 also
    carries `Retry-After`. Two answers are not problems: a strict gate's `412` is the
    verdict itself (`application/json`, as its `200` is), and an unknown address under
    `/ui/` is a `404` with the dashboard's HTML page, which says that it is unknown.

    A route's query parameters are the ones it lists: an unknown one, or one given twice
    (only the gate routes' `allow` and `require` repeat), is a 400 naming it, on the routes
    that take none too (`GET /jobs/{id}`, `DELETE /jobs/{id}`, `POST /jobs/{id}/retry`, …).
    Only the probes, `/metrics` and the dashboard's pages ignore a query string.

    Authentication is optional: when the server has tokens configured, every route except
    `/livez`, `/readyz` and `/metrics` needs `Authorization: Bearer <token>` (the scheme in
    any case). A missing or unknown token is 401 (with `WWW-Authenticate: Bearer`); a
    read-only token on a write route (`POST /jobs`, `POST /jobs/{id}/cancel`,
    `POST /jobs/{id}/retry`, `DELETE /jobs/{id}`) is 403. With a
    `metrics`-scoped token configured, `/metrics` needs a token too; that token opens nothing
    else (403 on every other route that needs a token, saying it is a metrics token).

    Every route may also answer:
    * **400** for an HTTP/1.1 request without a `Host` header, any request with more than
      one, or a `Host` that is not a `host[:port]` with a port of 0–65535 (RFC 9112 §3.2);
    * **421** when the server is bound to a loopback address and `Host` is not `localhost`,
      `127.0.0.1` or `[::1]` with its port (or an `--allowed-hosts` name): DNS rebinding.
      Names are compared lower-cased, without a trailing dot or a port's leading zeros, IPv6
      in its shortest form; an absolute-form target's authority stands for `Host`;
    * **403** for a request other than GET, HEAD or OPTIONS (a POST, a DELETE) whose
      `Origin` is neither the server's own nor in `--allowed-origins`: cross-site request
      forgery;
    * **405** for a method the route does not serve, with `Allow` listing those it does
      (every GET route also answers HEAD, without a body);
    * **413** for a body over 64 KiB on any route but `POST /jobs`, and **408** when a body
      does not arrive within `--idle-timeout` (`--upload-timeout` for `POST /jobs`);
    * **429**, with `Retry-After`, on a connection from a client address that already has
      `--max-connections-per-client` open (no cap unless the server sets one): answered
      before the request is read, and the connection closed.

    Every answer carries `X-Content-Type-Options: nosniff` and, but for the dashboard's
    assets (`no-cache`), `Cache-Control: no-store`; the HTML page also a
    `Content-Security-Policy` and `X-Frame-Options: DENY`. (The HTTP layer's own `414` and
    `431`, to a request line or headers too long to read, carry neither; their bodies are
    empty.) A connection must send complete
    request headers within `--header-timeout` (also the keep-alive idle limit) or it is
    closed.
  license:
    name: "MIT OR Apache-2.0"
    identifier: "MIT OR Apache-2.0"
security:
  - bearer: []
tags:
  - name: "ops"
    description: "Probes and metrics"
  - name: "jobs"
    description: "Certification jobs"
  - name: "certificates"
    description: "Stored certificates"
  - name: "gate"
    description: "Pass/fail verdicts on a statement of a certificate, under the gate's requirements"
  - name: "dashboard"
    description: "The HTML dashboard under /ui/ (static, embedded; its data requests carry the reader's token)"
paths:
  "/":
    get:
      operationId: "home"
      tags: ["dashboard"]
      summary: "Redirects to the dashboard (`/ui/`)"
      security: []
      responses:
        "303":
          description: "See the dashboard"
          headers:
            Location:
              description: "`/ui/`"
              required: true
              schema:
                const: "/ui/"
        "421":
          $ref: "#/components/responses/Misdirected"
  "/ui":
    get:
      operationId: "uiHome"
      tags: ["dashboard"]
      summary: "Redirects to the dashboard (`/ui/`), as `/` does"
      security: []
      responses:
        "303":
          description: "See the dashboard"
          headers:
            Location:
              description: "`/ui/`"
              required: true
              schema:
                const: "/ui/"
        "421":
          $ref: "#/components/responses/Misdirected"
  "/ui/":
    get:
      operationId: "uiJobs"
      tags: ["dashboard"]
      summary: "The jobs page (live list, progress, cancel and retry)"
      description: "The dashboard's static shell (the same page on every `/ui/…` route); its script renders the page from the JSON API, with the bearer token the reader enters (kept in sessionStorage)."
      security: []
      responses:
        "200":
          $ref: "#/components/responses/DashboardPage"
        "421":
          $ref: "#/components/responses/Misdirected"
  "/ui/jobs":
    get:
      operationId: "uiJobsAlias"
      tags: ["dashboard"]
      summary: "The jobs page (same as `/ui/`); `?status=` filters"
      description: "The dashboard's static shell (the same page on every `/ui/…` route); its script renders the page from the JSON API, with the bearer token the reader enters (kept in sessionStorage)."
      security: []
      responses:
        "200":
          $ref: "#/components/responses/DashboardPage"
        "421":
          $ref: "#/components/responses/Misdirected"
  "/ui/certificates":
    get:
      operationId: "uiCertificates"
      tags: ["dashboard"]
      summary: "The certificate listing (pick two or more to compare)"
      description: "The dashboard's static shell (the same page on every `/ui/…` route); its script renders the page from the JSON API, with the bearer token the reader enters (kept in sessionStorage)."
      security: []
      responses:
        "200":
          $ref: "#/components/responses/DashboardPage"
        "421":
          $ref: "#/components/responses/Misdirected"
  "/ui/certificates/{id}":
    get:
      operationId: "uiCertificate"
      tags: ["dashboard"]
      summary: "One certificate: headline in words, B_t/E_t plot, candidates, baselines, policy statements, input, config, gate tester"
      description: "The dashboard's static shell (the same page on every `/ui/…` route); its script renders the page from the JSON API, with the bearer token the reader enters (kept in sessionStorage)."
      security: []
      parameters:
        - name: "id"
          in: "path"
          required: true
          description: "A certificate id (the page reads it; an unknown one shows the API's 404)"
          schema:
            type: "string"
      responses:
        "200":
          $ref: "#/components/responses/DashboardPage"
        "421":
          $ref: "#/components/responses/Misdirected"
  "/ui/policies":
    get:
      operationId: "uiPolicies"
      tags: ["dashboard"]
      summary: "The policies (from `GET /policies`)"
      description: "The dashboard's static shell (the same page on every `/ui/…` route); its script renders the page from the JSON API, with the bearer token the reader enters (kept in sessionStorage)."
      security: []
      responses:
        "200":
          $ref: "#/components/responses/DashboardPage"
        "421":
          $ref: "#/components/responses/Misdirected"
  "/ui/policies/{policy_id}":
    get:
      operationId: "uiPolicy"
      tags: ["dashboard"]
      summary: "One policy's certificates over time, with gate verdicts"
      description: "The dashboard's static shell (the same page on every `/ui/…` route); its script renders the page from the JSON API, with the bearer token the reader enters (kept in sessionStorage)."
      security: []
      parameters:
        - name: "policy_id"
          in: "path"
          required: true
          description: "A policy id, percent-encoded"
          schema:
            type: "string"
      responses:
        "200":
          $ref: "#/components/responses/DashboardPage"
        "421":
          $ref: "#/components/responses/Misdirected"
  "/ui/compare":
    get:
      operationId: "uiCompare"
      tags: ["dashboard"]
      summary: "Two or more certificates side by side (`?ids=a,b,…`)"
      description: "The dashboard's static shell (the same page on every `/ui/…` route); its script renders the page from the JSON API, with the bearer token the reader enters (kept in sessionStorage)."
      security: []
      responses:
        "200":
          $ref: "#/components/responses/DashboardPage"
        "421":
          $ref: "#/components/responses/Misdirected"
  "/ui/assets/{file}":
    get:
      operationId: "uiAsset"
      tags: ["dashboard"]
      summary: "An embedded dashboard asset: its scripts, styles, icon, and the vendored uPlot with its licence"
      security: []
      parameters:
        - name: "file"
          in: "path"
          required: true
          description: "The asset's name, e.g. `app.js`, `uPlot.iife.min.js`"
          schema:
            type: "string"
      responses:
        "200":
          description: "The asset (`Cache-Control: no-cache`)"
          headers:
            X-Content-Type-Options:
              $ref: "#/components/headers/NoSniff"
          content:
            "text/javascript":
              schema:
                type: "string"
            "text/css":
              schema:
                type: "string"
            "text/plain":
              schema:
                type: "string"
            "image/svg+xml":
              schema:
                type: "string"
        "404":
          $ref: "#/components/responses/NotFound"
        "421":
          $ref: "#/components/responses/Misdirected"
  "/livez":
    get:
      operationId: "livez"
      tags: ["ops"]
      summary: "Liveness probe"
      security: []
      responses:
        "200":
          description: "The process is up"
          content:
            "text/plain":
              schema:
                type: "string"
                description: "`ok`"
        "421":
          $ref: "#/components/responses/Misdirected"
  "/readyz":
    get:
      operationId: "readyz"
      tags: ["ops"]
      summary: "Readiness probe"
      description: "503 while draining, while the database does not answer within 0.8 s, or while the data directory's `uploads/` and `tmp/` are not writable directories (a lost volume mount)."
      security: []
      responses:
        "200":
          description: "Ready to take jobs"
          content:
            "application/json":
              schema:
                $ref: "#/components/schemas/Ready"
        "421":
          $ref: "#/components/responses/Misdirected"
        "503":
          $ref: "#/components/responses/ServiceUnavailable"
  "/metrics":
    get:
      operationId: "metrics"
      tags: ["ops"]
      summary: "Prometheus metrics"
      description: "This process's counters, and the store's job counts when the store answers within 2 s (`riskcert_store_up` says whether they are there): a database outage leaves out only those."
      security: []
      responses:
        "200":
          description: "Prometheus text exposition format 0.0.4"
          content:
            "text/plain; version=0.0.4":
              schema:
                type: "string"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "421":
          $ref: "#/components/responses/Misdirected"
  "/jobs":
    post:
      operationId: "createJob"
      tags: ["jobs"]
      summary: "Submit rollouts for certification"
      description: |
        The body is either raw rollouts (`application/x-mcap`, `application/json` or
        `application/x-ndjson`, each optionally gzip-compressed: `Content-Encoding: gzip`, or
        just gzip bytes, detected by their magic bytes) or `multipart/form-data` with the parts
        `validation` (required), `test` (optional) and `config` (optional JSON object).

        Every query pair is a config setting in dot-path form, as `--set` on the command line
        (`?preset=paper&loss.clip=500000&seed=3`), except `incumbent`. Each is given once: a
        setting or `incumbent` given twice is a 400 (on every route, only the gate routes'
        `allow` and `require` repeat).

        `incumbent=CERTIFICATE_ID` compares the candidate (these rollouts) with the incumbent
        policy whose certificate that is: the job reads the validation upload the incumbent's
        certificate was computed on, and the certificate gets a `comparison` block and
        `incumbent_id`. An unknown certificate is 404, one whose upload has been deleted
        (retention or `DELETE /jobs/{id}`) is 409, both before the body is read; if the upload
        is deleted after the 202, the job fails saying so.

        The rollouts and the config are validated before anything is stored: invalid ones are
        422 with a detail naming the episode, step or field, or the config key.
      parameters:
        - name: "incumbent"
          in: "query"
          required: false
          description: |
            Certificate id of the incumbent policy to compare with. Its job's validation upload
            must still be stored (404 for an unknown certificate, 409 for a deleted upload, 422
            when the comparison refuses the two, computed before the 202: other observation or
            action dimensions, another declared env_id, max_episode_steps or return_range, an
            episode over the time limit, a repeated episode, or this very upload; 400 when
            empty). Stored in the job's
            `request.incumbent`, covered by the Idempotency-Key comparison.
          schema:
            type: "string"
            minLength: 1
        - name: "settings"
          in: "query"
          description: |
            Any query pair `key=value` other than `incumbent` is a config setting: `key` is a dot path into the
            certificate's `config` (`preset`, `loss.clip`, `seed`, `train.epochs`, ...), `value`
            is parsed as `--set key=value` would be. An unknown key or a bad value is 422.
          style: "form"
          explode: true
          schema:
            type: "object"
            additionalProperties:
              type: "string"
        - name: "Idempotency-Key"
          in: "header"
          required: false
          description: |
            1 to 255 visible ASCII characters. The same key with the same request (the bytes of
            every part and the config) answers 202 with the same job and
            `Idempotent-Replayed: true`; the same key with a different request is 422.
          schema:
            type: "string"
            minLength: 1
            maxLength: 255
            pattern: "^[!-~]+$"
        - name: "Content-Encoding"
          in: "header"
          required: false
          description: "`gzip` for a compressed raw body (gzip magic bytes are detected without it)"
          schema:
            enum: ["gzip"]
      requestBody:
        required: true
        content:
          "application/x-mcap":
            schema:
              type: "string"
              contentMediaType: "application/x-mcap"
              description: "An MCAP file: one message per step on `/rollout/step`"
          "application/json":
            schema:
              type: "string"
              contentMediaType: "application/json"
              description: "Rollouts as one JSON document (optionally gzip bytes)"
          "application/x-ndjson":
            schema:
              type: "string"
              contentMediaType: "application/x-ndjson"
              description: "Rollouts as JSON lines (optionally gzip bytes)"
          "multipart/form-data":
            schema:
              type: "object"
              required: ["validation"]
              properties:
                validation:
                  type: "string"
                  contentMediaType: "application/octet-stream"
                  description: "The validation rollouts (MCAP, JSON or JSON lines; optionally gzip), a file"
                test:
                  type: "string"
                  contentMediaType: "application/octet-stream"
                  description: "Held-out test rollouts, a file"
                config:
                  type: "object"
                  description: "The certificate's `config` keys, nested (query settings apply on top)"
              additionalProperties: false
            encoding:
              validation:
                contentType: "application/octet-stream, application/x-mcap, application/json, application/x-ndjson, application/gzip"
              test:
                contentType: "application/octet-stream, application/x-mcap, application/json, application/x-ndjson, application/gzip"
              config:
                contentType: "application/json"
      responses:
        "202":
          description: "Accepted: the job is queued (or, on an idempotent replay, the existing job)"
          headers:
            Location:
              $ref: "#/components/headers/Location"
            Idempotent-Replayed:
              description: "`true` when the answer is a replay of an earlier request with the same Idempotency-Key"
              required: false
              schema:
                const: "true"
          content:
            "application/json":
              schema:
                $ref: "#/components/schemas/Job"
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "403":
          $ref: "#/components/responses/Forbidden"
        "404":
          description: "`incumbent` names no certificate. Nothing is stored."
          content:
            "application/problem+json":
              schema:
                $ref: "#/components/schemas/Problem"
        "408":
          $ref: "#/components/responses/RequestTimeout"
        "409":
          description: |
            The `incumbent` certificate's validation upload is no longer stored (deleted by
            `--retain-uploads`, `--delete-failed-uploads` or `DELETE /jobs/{id}`): certify the
            incumbent's rollouts again and name the new certificate. Nothing is stored.
          content:
            "application/problem+json":
              schema:
                $ref: "#/components/schemas/Problem"
        "413":
          description: |
            The body is over `--max-upload-bytes` (`urn:riskcert:problem:payload-too-large`),
            or what it decodes to is over a limit checked while it is read
            (`urn:riskcert:problem:content-too-large`): decoded bytes after gzip
            (`--max-decoded-bytes`), the longest JSONL line or JSON document
            (`--max-line-bytes`), episodes (`--max-episodes`) or steps (`--max-steps`); the
            detail names the limit and its value. Nothing is stored.
          content:
            "application/problem+json":
              schema:
                $ref: "#/components/schemas/Problem"
        "415":
          $ref: "#/components/responses/UnsupportedMediaType"
        "421":
          $ref: "#/components/responses/Misdirected"
        "422":
          description: |
            Invalid rollouts or config (the detail names the episode, step or field, or the
            config key, including every setting guard the fit would enforce), a setting over
            its absolute maximum, a job whose estimated cost is over `--max-job-cost` (FLOPs)
            or `--max-job-memory` (the detail gives the estimate and the limit), an `incumbent`
            the comparison refuses (other dimensions, task, horizon or declared range, an
            episode over the time limit, a repeated episode, this upload itself), or an
            Idempotency-Key reused with
            a different request. Nothing is stored.
          content:
            "application/problem+json":
              schema:
                $ref: "#/components/schemas/Problem"
        "503":
          description: |
            Draining, the queue is full, the database is unreachable, the server is out of
            disk space (`Retry-After: 60`; nothing is stored), or every validation slot
            (`--max-validations`) stayed busy for 30 s. `Retry-After` says when to retry.
          headers:
            Retry-After:
              $ref: "#/components/headers/RetryAfter"
          content:
            "application/problem+json":
              schema:
                $ref: "#/components/schemas/Problem"
    get:
      operationId: "listJobs"
      tags: ["jobs"]
      summary: "List jobs, newest first"
      parameters:
        - name: "status"
          in: "query"
          required: false
          schema:
            $ref: "#/components/schemas/JobStatus"
        - $ref: "#/components/parameters/Limit"
        - $ref: "#/components/parameters/Cursor"
        - $ref: "#/components/parameters/Offset"
      responses:
        "200":
          description: "One page of jobs"
          content:
            "application/json":
              schema:
                $ref: "#/components/schemas/JobList"
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "403":
          $ref: "#/components/responses/Forbidden"
        "421":
          $ref: "#/components/responses/Misdirected"
  "/jobs/{id}":
    get:
      operationId: "getJob"
      tags: ["jobs"]
      summary: "One job"
      parameters:
        - $ref: "#/components/parameters/JobId"
      responses:
        "200":
          description: "The job"
          content:
            "application/json":
              schema:
                $ref: "#/components/schemas/Job"
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "403":
          $ref: "#/components/responses/Forbidden"
        "404":
          $ref: "#/components/responses/NotFound"
        "421":
          $ref: "#/components/responses/Misdirected"
    delete:
      operationId: "deleteJobUpload"
      tags: ["jobs"]
      summary: "Delete a queued or finished job's upload"
      description: |
        The job and its certificate and portion rows stay; the job (and its certificate) get
        `upload_deleted_at`, and the job can no longer be retried. A queued job is cancelled.
        The file itself goes once no other job with the same bytes needs it. Deleting twice
        is the same as once. Needs a write token.
      parameters:
        - $ref: "#/components/parameters/JobId"
      responses:
        "200":
          description: "The job, with `upload_deleted_at` set"
          content:
            "application/json":
              schema:
                $ref: "#/components/schemas/Job"
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "403":
          $ref: "#/components/responses/Forbidden"
        "404":
          $ref: "#/components/responses/NotFound"
        "409":
          $ref: "#/components/responses/Conflict"
        "421":
          $ref: "#/components/responses/Misdirected"
  "/jobs/{id}/cancel":
    post:
      operationId: "cancelJob"
      tags: ["jobs"]
      summary: "Request cancellation of a queued or running job"
      parameters:
        - $ref: "#/components/parameters/JobId"
      responses:
        "202":
          description: "Cancellation requested (`cancel_requested: true`); a queued job is cancelled at once"
          content:
            "application/json":
              schema:
                $ref: "#/components/schemas/Job"
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "403":
          $ref: "#/components/responses/Forbidden"
        "404":
          $ref: "#/components/responses/NotFound"
        "408":
          $ref: "#/components/responses/RequestTimeout"
        "409":
          $ref: "#/components/responses/Conflict"
        "413":
          $ref: "#/components/responses/PayloadTooLarge"
        "421":
          $ref: "#/components/responses/Misdirected"
  "/jobs/{id}/retry":
    post:
      operationId: "retryJob"
      tags: ["jobs"]
      summary: "Queue a new job from a finished job's stored upload and settings"
      description: |
        The new job has the same uploads, settings and labels, and `retry_of` naming the old
        job. 409 while the job is queued or running, or once its upload was deleted. Needs a
        write token.
      parameters:
        - $ref: "#/components/parameters/JobId"
        - name: "Idempotency-Key"
          in: "header"
          required: false
          description: |
            1 to 255 visible ASCII characters. The same key on a retry of the same job answers
            202 with the job the first retry queued and `Idempotent-Replayed: true` (a double
            click queues one job); a key already used for anything else is 422.
          schema:
            type: "string"
            minLength: 1
            maxLength: 255
            pattern: "^[!-~]+$"
      responses:
        "202":
          description: "The new job, queued (or, on an idempotent replay, the one queued before)"
          headers:
            Location:
              $ref: "#/components/headers/Location"
            Idempotent-Replayed:
              description: "`true` when the answer is a replay of an earlier retry with the same Idempotency-Key"
              required: false
              schema:
                const: "true"
          content:
            "application/json":
              schema:
                $ref: "#/components/schemas/Job"
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "403":
          $ref: "#/components/responses/Forbidden"
        "404":
          $ref: "#/components/responses/NotFound"
        "409":
          $ref: "#/components/responses/Conflict"
        "413":
          $ref: "#/components/responses/PayloadTooLarge"
        "421":
          $ref: "#/components/responses/Misdirected"
        "422":
          description: "The Idempotency-Key was already used for another request"
          content:
            "application/problem+json":
              schema:
                $ref: "#/components/schemas/Problem"
        "503":
          $ref: "#/components/responses/ServiceUnavailable"
  "/jobs/{id}/gate":
    get:
      operationId: "gateJob"
      tags: ["gate"]
      summary: "Verdict on a statement of the job's certificate"
      description: |
        A job that has not succeeded is `inconclusive` (never `pass`), and so is a statement
        this certificate does not make and a requirement it does not meet. A metric that is
        not a gateable statement, a malformed requirement or an unknown policy is a 400.
      parameters:
        - $ref: "#/components/parameters/JobId"
        - $ref: "#/components/parameters/GatePolicy"
        - $ref: "#/components/parameters/GateMetric"
        - $ref: "#/components/parameters/GateMax"
        - $ref: "#/components/parameters/GateMin"
        - $ref: "#/components/parameters/GateMinConfidence"
        - $ref: "#/components/parameters/GateAllow"
        - $ref: "#/components/parameters/GateRequire"
        - $ref: "#/components/parameters/GateIncumbent"
        - $ref: "#/components/parameters/GateStrict"
      responses:
        "200":
          description: "The verdict (any verdict unless strict=true, then only pass)"
          content:
            "application/json":
              schema:
                $ref: "#/components/schemas/Verdict"
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "403":
          $ref: "#/components/responses/Forbidden"
        "404":
          $ref: "#/components/responses/NotFound"
        "412":
          $ref: "#/components/responses/GateFailed"
        "421":
          $ref: "#/components/responses/Misdirected"
  "/certificates":
    get:
      operationId: "listCertificates"
      tags: ["certificates"]
      summary: "List certificates, newest first"
      parameters:
        - name: "policy_id"
          in: "query"
          required: false
          description: "Only certificates whose `input.metadata.policy_id` equals this"
          schema:
            type: "string"
        - name: "env_id"
          in: "query"
          required: false
          description: "Only certificates whose `input.metadata.env_id` equals this"
          schema:
            type: "string"
        - $ref: "#/components/parameters/Limit"
        - $ref: "#/components/parameters/Cursor"
        - $ref: "#/components/parameters/Offset"
      responses:
        "200":
          description: "One page of certificate summaries"
          content:
            "application/json":
              schema:
                $ref: "#/components/schemas/CertificateList"
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "403":
          $ref: "#/components/responses/Forbidden"
        "421":
          $ref: "#/components/responses/Misdirected"
  "/certificates/{id}":
    get:
      operationId: "getCertificate"
      tags: ["certificates"]
      summary: "One certificate, as `riskcert certify` writes it"
      parameters:
        - $ref: "#/components/parameters/CertificateId"
      responses:
        "200":
          description: "The certificate"
          content:
            "application/json":
              schema:
                $ref: "#/components/schemas/Certificate"
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "403":
          $ref: "#/components/responses/Forbidden"
        "404":
          $ref: "#/components/responses/NotFound"
        "421":
          $ref: "#/components/responses/Misdirected"
  "/certificates/{id}/portions":
    get:
      operationId: "listCertificatePortions"
      tags: ["certificates"]
      summary: "The certificate's per-stage rows, for every chain that was fitted"
      parameters:
        - $ref: "#/components/parameters/CertificateId"
      responses:
        "200":
          description: "The portions"
          content:
            "application/json":
              schema:
                $ref: "#/components/schemas/PortionList"
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "403":
          $ref: "#/components/responses/Forbidden"
        "404":
          $ref: "#/components/responses/NotFound"
        "421":
          $ref: "#/components/responses/Misdirected"
  "/certificates/{id}/gate":
    get:
      operationId: "gateCertificate"
      tags: ["gate"]
      summary: "Verdict on a statement of the certificate"
      description: |
        `inconclusive` (never `pass`) when the certificate does not make the statement or does
        not meet a requirement. A metric that is not a gateable statement, a malformed
        requirement or an unknown policy is a 400 naming it.
      parameters:
        - $ref: "#/components/parameters/CertificateId"
        - $ref: "#/components/parameters/GatePolicy"
        - $ref: "#/components/parameters/GateMetric"
        - $ref: "#/components/parameters/GateMax"
        - $ref: "#/components/parameters/GateMin"
        - $ref: "#/components/parameters/GateMinConfidence"
        - $ref: "#/components/parameters/GateAllow"
        - $ref: "#/components/parameters/GateRequire"
        - $ref: "#/components/parameters/GateIncumbent"
        - $ref: "#/components/parameters/GateStrict"
      responses:
        "200":
          description: "The verdict (any verdict unless strict=true, then only pass)"
          content:
            "application/json":
              schema:
                $ref: "#/components/schemas/Verdict"
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "403":
          $ref: "#/components/responses/Forbidden"
        "404":
          $ref: "#/components/responses/NotFound"
        "412":
          $ref: "#/components/responses/GateFailed"
        "421":
          $ref: "#/components/responses/Misdirected"
  "/policies":
    get:
      operationId: "listPolicies"
      tags: ["certificates"]
      summary: "Every policy_id of the stored certificates, with its certificate count, environments and latest certificate; the policy with the newest certificate first"
      description: "The certificates grouped by policy_id (exact counts, however many certificates); lists at most 10000 policies, those with the newest certificates, and says `truncated` when there were more. Certificates without a policy_id are not listed."
      responses:
        "200":
          description: "The policies"
          content:
            "application/json":
              schema:
                $ref: "#/components/schemas/PolicyList"
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "403":
          $ref: "#/components/responses/Forbidden"
        "421":
          $ref: "#/components/responses/Misdirected"
  "/gate/flagger":
    post:
      operationId: "gateFlagger"
      tags: ["gate"]
      summary: "Flagger webhook: 200 lets the rollout advance, 412 holds it"
      requestBody:
        required: true
        content:
          "application/json":
            schema:
              $ref: "#/components/schemas/FlaggerWebhook"
      responses:
        "200":
          description: "The verdict is pass"
          content:
            "application/json":
              schema:
                $ref: "#/components/schemas/Verdict"
        "400":
          $ref: "#/components/responses/BadRequest"
        "401":
          $ref: "#/components/responses/Unauthorized"
        "403":
          $ref: "#/components/responses/Forbidden"
        "408":
          $ref: "#/components/responses/RequestTimeout"
        "412":
          $ref: "#/components/responses/GateFailed"
        "413":
          $ref: "#/components/responses/PayloadTooLarge"
        "415":
          $ref: "#/components/responses/UnsupportedMediaType"
        "421":
          $ref: "#/components/responses/Misdirected"
components:
  securitySchemes:
    bearer:
      type: "http"
      scheme: "bearer"
      description: "A token from the server's configured token list (read-only or read-write)"
  headers:
    Location:
      description: "`/jobs/{id}` of the job"
      required: true
      schema:
        type: "string"
    RetryAfter:
      description: "Seconds to wait before trying again"
      required: true
      schema:
        type: "integer"
        minimum: 0
    WWWAuthenticate:
      description: "`Bearer`"
      required: true
      schema:
        type: "string"
    NoSniff:
      description: "`nosniff`, on every answer"
      required: true
      schema:
        const: "nosniff"
  parameters:
    JobId:
      name: "id"
      in: "path"
      required: true
      description: "The job's UUID (anything else is 404)"
      schema:
        type: "string"
    CertificateId:
      name: "id"
      in: "path"
      required: true
      description: "The certificate's UUID (anything else is 404)"
      schema:
        type: "string"
    Limit:
      name: "limit"
      in: "query"
      required: false
      description: "Page size"
      schema:
        type: "integer"
        minimum: 1
        maximum: 500
        default: 50
    Cursor:
      name: "cursor"
      in: "query"
      required: false
      description: |
        Start after the row this opaque cursor names: the `next_cursor` of the previous page
        (keyset pagination: each page costs the same however deep). Not with `offset`.
      schema:
        type: "string"
        pattern: "^-?[0-9]+\\.[0-9a-fA-F-]{1,64}$"
    Offset:
      name: "offset"
      in: "query"
      required: false
      deprecated: true
      description: "Items to skip (deprecated: costs O(offset); follow `next_cursor` instead). Not with `cursor`."
      schema:
        type: "integer"
        minimum: 0
        default: 0
    GatePolicy:
      name: "policy"
      in: "query"
      required: false
      description: |
        A named gate policy of the server's `--gate-policies` file: it supplies the metric,
        the target and the requirements (its `env_id` override for the certificate's
        environment, if it has one). With `policy`, only `strict` may be given besides; an
        unknown name is a 400 naming it.
      schema:
        type: "string"
        minLength: 1
    GateMetric:
      name: "metric"
      in: "query"
      required: false
      description: |
        The statement's dot path (required unless `policy` is given): an upper bound
        (`value_risk.bound`, `value_risk.bound_raw`, `policy.failure_rate_upper_bound`,
        `policy.cvar_upper_bound`, `policy.return_upper_bound`,
        `comparison.failure_rate_difference_upper_bound`) or a lower bound
        (`policy.return_lower_bound`, `comparison.return_difference_lower_bound`); a policy
        or comparison statement may be named with `.value`. Anything else is a 400.
      schema:
        type: "string"
        minLength: 1
    GateMax:
      name: "max"
      in: "query"
      required: false
      description: "Pass when value <= max; for upper bounds. Exactly one of `max` and `min` is given."
      schema:
        type: "number"
    GateMin:
      name: "min"
      in: "query"
      required: false
      description: "Pass when value >= min; for lower bounds. Exactly one of `max` and `min` is given."
      schema:
        type: "number"
    GateMinConfidence:
      name: "min_confidence"
      in: "query"
      required: false
      description: |
        The statement's confidence (`value_risk.confidence` = 1 − δ − δ_mc, a policy
        statement's `confidence` or 1 − its `delta`) must be at least this; below it the
        verdict is `inconclusive`.
      schema:
        type: "number"
        minimum: 0
        maximum: 1
        default: 0.95
    GateAllow:
      name: "allow"
      in: "query"
      required: false
      description: |
        Assumptions accepted besides `iid_episodes` (repeatable, or comma-separated), e.g.
        `allow=iid_transitions`. A certificate whose `assumes` lists anything else is
        `inconclusive`.
      style: "form"
      explode: true
      schema:
        type: "array"
        items:
          type: "string"
          minLength: 1
    GateRequire:
      name: "require"
      in: "query"
      required: false
      description: |
        Settings the certificate's resolved `config` must have, as `KEY:VALUE` (repeatable,
        or comma-separated; `KEY=VALUE` too), e.g. `require=loss.clip:500000`. A value that
        reads as JSON is compared as JSON with numbers compared numerically (`5e5` =
        `500000`), anything else as a string (`sample_unit:episode`). A missing or different
        setting makes the verdict `inconclusive`.
      style: "form"
      explode: true
      schema:
        type: "array"
        items:
          type: "string"
          minLength: 3
    GateIncumbent:
      name: "incumbent"
      in: "query"
      required: false
      description: |
        For a comparison statement, and required for one: the certificate ids of the
        incumbents the gate trusts (repeatable, or comma-separated), e.g. the certificate of
        the policy deployed now. The submitter names a job's incumbent, so a comparison with
        any other incumbent is `inconclusive`. A gate on a comparison statement without
        `incumbent` (from the query or its policy), `incumbent` on any other statement, and
        `incumbent` with a `policy` that fixes its own are 400s. Allowed beside `policy`.
      style: "form"
      explode: true
      schema:
        type: "array"
        items:
          type: "string"
          minLength: 1
          maxLength: 200
    GateStrict:
      name: "strict"
      in: "query"
      required: false
      description: "Answer 412 (with the verdict) when the verdict is not pass"
      schema:
        type: "boolean"
        default: false
  responses:
    DashboardPage:
      description: "The dashboard's HTML shell"
      headers:
        Content-Security-Policy:
          description: "`default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; img-src 'self'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'` (no inline script or style)"
          required: true
          schema:
            type: "string"
        X-Frame-Options:
          description: "`DENY`"
          required: true
          schema:
            const: "DENY"
        X-Content-Type-Options:
          $ref: "#/components/headers/NoSniff"
      content:
        "text/html":
          schema:
            type: "string"
    BadRequest:
      description: "Malformed request: a bad, unknown or repeated query parameter (only a gate's `allow` and `require` repeat), header or multipart body"
      content:
        "application/problem+json":
          schema:
            $ref: "#/components/schemas/Problem"
    Unauthorized:
      description: "Tokens are configured and the bearer token is missing or unknown"
      headers:
        WWW-Authenticate:
          $ref: "#/components/headers/WWWAuthenticate"
      content:
        "application/problem+json":
          schema:
            $ref: "#/components/schemas/Problem"
    Forbidden:
      description: "A read-only token on a write route, a metrics token on any route but /metrics, or a POST or DELETE whose Origin is another site's"
      content:
        "application/problem+json":
          schema:
            $ref: "#/components/schemas/Problem"
    NotFound:
      description: "No such job or certificate"
      content:
        "application/problem+json":
          schema:
            $ref: "#/components/schemas/Problem"
    Conflict:
      description: "The job's state forbids it: already finished (cancel), still queued or running (retry, or delete while running), or its upload was deleted (retry)"
      content:
        "application/problem+json":
          schema:
            $ref: "#/components/schemas/Problem"
    RequestTimeout:
      description: "No part of the body arrived for the server's upload idle timeout, or the whole body did not arrive within --upload-timeout (--idle-timeout on small routes); nothing was stored"
      content:
        "application/problem+json":
          schema:
            $ref: "#/components/schemas/Problem"
    PayloadTooLarge:
      description: "The body is over the server's maximum upload size (64 KiB on every route but POST /jobs)"
      content:
        "application/problem+json":
          schema:
            $ref: "#/components/schemas/Problem"
    UnsupportedMediaType:
      description: "A content type other than the four accepted ones"
      content:
        "application/problem+json":
          schema:
            $ref: "#/components/schemas/Problem"
    UnprocessableContent:
      description: |
        Invalid rollouts or config (the detail names the episode, step or field, or the config
        key), or an Idempotency-Key reused with a different request. Nothing is stored.
      content:
        "application/problem+json":
          schema:
            $ref: "#/components/schemas/Problem"
    ServiceUnavailable:
      description: "Draining, the queue is full, or the database is unreachable"
      headers:
        Retry-After:
          $ref: "#/components/headers/RetryAfter"
      content:
        "application/problem+json":
          schema:
            $ref: "#/components/schemas/Problem"
    Misdirected:
      description: "The Host header is not a name of this server (a loopback server accepts localhost, 127.0.0.1 and [::1] with its port, and --allowed-hosts)"
      content:
        "application/problem+json":
          schema:
            $ref: "#/components/schemas/Problem"
    GateFailed:
      description: "The verdict is not pass (fail, or inconclusive: no certificate, an absent statement, a requirement not met)"
      content:
        "application/json":
          schema:
            $ref: "#/components/schemas/Verdict"
  schemas:
    Problem:
      type: "object"
      description: "RFC 9457 problem details"
      required: ["type", "title", "status", "detail"]
      properties:
        type:
          type: "string"
          pattern: "^urn:riskcert:problem:"
          description: "`urn:riskcert:problem:<slug>`"
        title:
          type: "string"
          description: "Short, the same for every problem of this type"
        status:
          type: "integer"
          minimum: 400
          maximum: 599
        detail:
          type: "string"
          description: "The precise message"
    Ready:
      type: "object"
      required: ["status"]
      properties:
        status:
          const: "ready"
    JobStatus:
      enum: ["queued", "running", "succeeded", "failed", "cancelled"]
    Chain:
      enum: ["recursive", "nr-ni", "nr-i"]
    Job:
      type: "object"
      required:
        - "id"
        - "status"
        - "created_at"
        - "updated_at"
        - "started_at"
        - "finished_at"
        - "attempts"
        - "cancel_requested"
        - "progress"
        - "error"
        - "certificate_id"
        - "input"
        - "request"
        - "policy_id"
        - "env_id"
      properties:
        id:
          type: "string"
          format: "uuid"
        status:
          $ref: "#/components/schemas/JobStatus"
        created_at:
          type: "string"
          format: "date-time"
        updated_at:
          type: "string"
          format: "date-time"
        started_at:
          type: ["string", "null"]
          format: "date-time"
        finished_at:
          type: ["string", "null"]
          format: "date-time"
        attempts:
          type: "integer"
          minimum: 0
          description: "Runs started (claims), whatever their end"
        lease_losses:
          type: "integer"
          minimum: 0
          description: "Runs that ended without an outcome (the lease expired: the process died); the job is failed after 5"
        releases:
          type: "integer"
          minimum: 0
          description: "Runs handed back to the queue at a graceful shutdown (never counted as a crash)"
        retry_of:
          type: ["string", "null"]
          format: "uuid"
          description: "The job this one re-runs (POST /jobs/{id}/retry)"
        upload_deleted_at:
          type: ["string", "null"]
          format: "date-time"
          description: "When the job's upload was deleted (retention or DELETE /jobs/{id})"
        cancel_requested:
          type: "boolean"
        progress:
          description: "Where a running job is (its latest heartbeat); null while queued and once finished"
          anyOf:
            - $ref: "#/components/schemas/Progress"
            - type: "null"
        error:
          type: ["string", "null"]
          description: "Why a failed job failed; for a job whose stored row is damaged (a corrupt or hand-edited database), what of it is corrupt"
        certificate_id:
          type: ["string", "null"]
          format: "uuid"
          description: "Set when the job has succeeded"
        input:
          type: "object"
          required: ["sha256", "format", "bytes", "episodes", "steps", "test_sha256"]
          properties:
            sha256:
              type: "string"
              pattern: "^[0-9a-f]{64}$"
              description: "Of the uploaded validation bytes"
            format:
              enum: ["json", "jsonl", "mcap"]
            bytes:
              type: "integer"
              minimum: 0
            episodes:
              type: "integer"
              minimum: 1
            steps:
              type: "integer"
              minimum: 1
            test_sha256:
              type: ["string", "null"]
              pattern: "^[0-9a-f]{64}$"
        request:
          type: ["object", "null"]
          description: "What the submission asked for; null when the stored row's request is damaged (the job cannot run then: `error` says so)"
          required: ["config", "sets"]
          properties:
            config:
              type: ["object", "null"]
              description: "The multipart `config` part, if any"
            sets:
              type: "array"
              description: "The query settings, in order, as [key, value] pairs"
              items:
                type: "array"
                minItems: 2
                maxItems: 2
                items:
                  type: "string"
            incumbent:
              type: ["string", "null"]
              description: "The `incumbent` certificate id the job compares with, if any"
        policy_id:
          type: ["string", "null"]
          description: "`policy_id` of the rollouts' metadata"
        env_id:
          type: ["string", "null"]
          description: "`env_id` of the rollouts' metadata"
    Progress:
      type: "object"
      required: ["chain", "stage", "stages"]
      properties:
        chain:
          $ref: "#/components/schemas/Chain"
        stage:
          type: "integer"
          minimum: 1
        stages:
          type: "integer"
          minimum: 1
        epoch:
          type: ["integer", "null"]
          minimum: 0
        batch:
          type: ["integer", "null"]
          minimum: 0
        batches:
          type: ["integer", "null"]
          minimum: 0
        loss:
          type: ["number", "null"]
          description: "The current training loss"
        chains:
          type: "object"
          description: |
            Every chain reported so far, with its stage. Chains are fitted at once; the fields
            above describe the one with the most stages, so that they only move forward.
          additionalProperties:
            type: "object"
            required: ["stage", "stages"]
            properties:
              stage:
                type: "integer"
                minimum: 1
              stages:
                type: "integer"
                minimum: 1
    JobList:
      type: "object"
      required: ["items", "limit", "offset", "next_offset"]
      properties:
        items:
          type: "array"
          items:
            $ref: "#/components/schemas/Job"
        limit:
          type: "integer"
          minimum: 1
          maximum: 500
        offset:
          type: "integer"
          minimum: 0
        next_offset:
          type: ["integer", "null"]
          minimum: 0
          description: "The offset of the next page; null on the last page and with `cursor` (deprecated)"
        next_cursor:
          type: ["string", "null"]
          description: "Pass as `cursor` for the next page; null on the last page"
    CertificateSummary:
      type: "object"
      required: ["id", "job_id", "created_at", "policy_id", "env_id", "method", "bound", "bound_raw"]
      properties:
        id:
          type: "string"
          format: "uuid"
        job_id:
          type: "string"
          format: "uuid"
        created_at:
          type: "string"
          format: "date-time"
        policy_id:
          type: ["string", "null"]
        env_id:
          type: ["string", "null"]
        method:
          enum: ["recursive", "nr-ni", "nr-i", "constant", "holdout", null]
          description: "`value_risk.method` (null when the certificate has no value_risk)"
        bound:
          type: ["number", "null"]
          minimum: 0
          maximum: 1
          description: "`value_risk.bound`"
        bound_raw:
          type: ["number", "null"]
          description: "`value_risk.bound_raw`"
    PolicyList:
      type: "object"
      required: ["items", "truncated"]
      properties:
        items:
          type: "array"
          items:
            $ref: "#/components/schemas/PolicySummary"
        truncated:
          type: "boolean"
          description: "true when more policies exist than one answer lists (10000): the policies whose newest certificates are oldest are left out"
    PolicySummary:
      type: "object"
      required: ["policy_id", "certificates", "env_ids", "latest"]
      properties:
        policy_id:
          type: "string"
        certificates:
          type: "integer"
          minimum: 1
          description: "How many stored certificates name this policy_id"
        env_ids:
          type: "array"
          items:
            type: "string"
          description: "The env_ids of those certificates, sorted"
        latest:
          type: "object"
          required: ["id", "created_at", "method", "bound", "bound_raw"]
          description: "The policy's newest certificate"
          properties:
            id:
              type: "string"
              format: "uuid"
            created_at:
              type: "string"
              format: "date-time"
            method:
              type: ["string", "null"]
              description: "`value_risk.method`"
            bound:
              type: ["number", "null"]
              description: "`value_risk.bound`"
            bound_raw:
              type: ["number", "null"]
              description: "`value_risk.bound_raw`"
    CertificateList:
      type: "object"
      required: ["items", "limit", "offset", "next_offset"]
      properties:
        items:
          type: "array"
          items:
            $ref: "#/components/schemas/CertificateSummary"
        limit:
          type: "integer"
          minimum: 1
          maximum: 500
        offset:
          type: "integer"
          minimum: 0
        next_offset:
          type: ["integer", "null"]
          minimum: 0
        next_cursor:
          type: ["string", "null"]
          description: "Pass as `cursor` for the next page; null on the last page"
    Portion:
      type: "object"
      required:
        - "chain"
        - "index"
        - "episodes"
        - "n_train"
        - "n_bound"
        - "kl"
        - "epsilon"
        - "e_t"
        - "b_t"
        - "train_loss"
        - "seconds"
      properties:
        chain:
          $ref: "#/components/schemas/Chain"
        index:
          type: "integer"
          minimum: 1
        episodes:
          type: "array"
          description: "[from, to) in upload order"
          minItems: 2
          maxItems: 2
          items:
            type: "integer"
            minimum: 0
        n_train:
          type: "integer"
          minimum: 0
        n_bound:
          type: "integer"
          minimum: 0
        kl:
          type: "number"
          minimum: 0
        epsilon:
          type: "number"
        e_t:
          type: ["number", "null"]
          description: "Excess-loss bound; null for stage 1"
        b_t:
          type: "number"
        train_loss:
          type: ["number", "null"]
        seconds:
          type: ["number", "null"]
    PortionList:
      type: "object"
      required: ["certificate_id", "items"]
      properties:
        certificate_id:
          type: "string"
          format: "uuid"
        items:
          type: "array"
          items:
            $ref: "#/components/schemas/Portion"
    Verdict:
      type: "object"
      description: |
        The outcome, the numbers compared and the trust behind them. `confidence`,
        `assumptions`, `requirements` and `policy` are in every verdict of this server (older
        servers omit them).
      required:
        - "verdict"
        - "metric"
        - "value"
        - "target"
        - "comparison"
        - "margin"
        - "reason"
        - "certificate_id"
        - "job_id"
        - "job_status"
      properties:
        verdict:
          enum: ["pass", "fail", "inconclusive"]
        metric:
          type: "string"
          description: "The dot path that was read, e.g. `value_risk.bound`"
        value:
          type: ["number", "null"]
          description: "The metric's value; null when missing or not numeric"
        target:
          type: "number"
          description: "The `max` or `min` asked for"
        comparison:
          enum: ["max", "min"]
        margin:
          type: ["number", "null"]
          description: "target - value for max, value - target for min (positive = passing with room)"
        reason:
          type: "string"
          description: "A human sentence"
        certificate_id:
          type: ["string", "null"]
          format: "uuid"
        job_id:
          type: ["string", "null"]
          format: "uuid"
        job_status:
          enum: ["queued", "running", "succeeded", "failed", "cancelled", null]
        confidence:
          type: ["number", "null"]
          minimum: 0
          maximum: 1
          description: "The probability with which the statement holds, as the certificate states it; null without a certificate"
        assumptions:
          type: "array"
          items:
            type: "string"
          description: "The certificate's `assumes` (empty without a certificate)"
        requirements:
          type: "array"
          description: "Each requirement checked against the certificate, in order: min_confidence, assumptions, then each required setting (empty without a certificate)"
          items:
            $ref: "#/components/schemas/RequirementResult"
        policy:
          type: ["string", "null"]
          description: "The named gate policy that supplied the gate, if any"
    RequirementResult:
      type: "object"
      required: ["requirement", "required", "actual", "met", "detail"]
      properties:
        requirement:
          type: "string"
          description: "`min_confidence`, `assumptions`, or `config.<key>` for a required setting"
        required:
          description: "The minimum confidence, the allowed assumptions, or the required value"
        actual:
          description: "What the certificate states (null when it states nothing)"
        met:
          type: "boolean"
        detail:
          type: "string"
          description: "A phrase, e.g. `confidence 0.05 < min_confidence 0.95`"
    FlaggerWebhook:
      type: "object"
      description: "What Flagger posts to a webhook; its metadata values are strings"
      required: ["metadata"]
      properties:
        name:
          type: "string"
        namespace:
          type: "string"
        phase:
          type: "string"
        metadata:
          type: "object"
          description: |
            Exactly one of `certificate_id` and `job_id`; then either `policy` (a named gate
            policy, nothing else but `incumbent` where the policy names none) or `metric` with
            exactly one of `max` and `min` and optional `min_confidence`, `allow`
            (comma-separated) and `require` (comma-separated `KEY:VALUE`), and `incumbent`
            (comma-separated certificate ids; required for a comparison statement), as the
            query parameters of the gate routes. A bad gate, or a key
            that is none of these, is a 400 whose detail starts with `metadata: `.
          properties:
            policy:
              type: "string"
              minLength: 1
            min_confidence:
              type: "string"
              description: "A number in [0, 1], as a string (default \"0.95\")"
            allow:
              type: "string"
              description: "Assumptions accepted besides iid_episodes, comma-separated"
            require:
              type: "string"
              description: "Required settings, comma-separated KEY:VALUE (e.g. \"loss.clip:500000\")"
            incumbent:
              type: "string"
              description: "The incumbents a comparison gate trusts: certificate ids, comma-separated"
            certificate_id:
              type: "string"
              minLength: 1
            job_id:
              type: "string"
              minLength: 1
            metric:
              type: "string"
              minLength: 1
            max:
              type: "string"
              description: "A number, as a string (e.g. \"0.05\")"
            min:
              type: "string"
              description: "A number, as a string"
          additionalProperties: false
          allOf:
            - oneOf:
                - required: ["certificate_id"]
                - required: ["job_id"]
            - oneOf:
                - required: ["policy"]
                - allOf:
                    - required: ["metric"]
                    - oneOf:
                        - required: ["max"]
                        - required: ["min"]
    Certificate:
      $ref: "./schemas/certificate.schema.json"
