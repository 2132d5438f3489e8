# Two comat-serve replicas on one shared registry, behind a round-robin proxy for REST and gRPC:
#   postgres    the registry's index (PostgreSQL)
#   s3          the registry's blobs (SeaweedFS with its S3 gateway)
#   bucket      a one-shot that creates the bucket, then exits
#   replica-a   comat-serve, built from the repository's Dockerfile, its own home (its own blob cache)
#   replica-b   the same
#   proxy       nginx: REST on :8000 and gRPC (HTTP/2) on :50051, each request to the next replica in turn
#   cli         comat, comat-eval and python on the same registry, for `docker compose run --rm cli ...`
# docs/deploy.md walks through it; tests/test_replicas.py runs the same topology without Docker.
# Passwords and keys come from deploy/.env (COMAT_DB_PASSWORD, COMAT_S3_ACCESS_KEY, COMAT_S3_SECRET_KEY); the
# defaults below are for a machine of your own only.
name: comat

x-registry-env: &registry-env
  COMAT_INDEX: postgresql://comat:${COMAT_DB_PASSWORD:-comat-dev-password}@postgres:5432/comat
  COMAT_BLOBS: s3://comat/models
  AWS_ENDPOINT_URL: http://s3:8333
  AWS_ACCESS_KEY_ID: ${COMAT_S3_ACCESS_KEY:-comat}
  AWS_SECRET_ACCESS_KEY: ${COMAT_S3_SECRET_KEY:-comat-dev-secret}
  AWS_DEFAULT_REGION: us-east-1

x-replica: &replica
  image: comat:local
  build:
    context: ..
    dockerfile: Dockerfile
  command: ["comat-serve", "--host", "0.0.0.0"]
  environment:
    <<: *registry-env
    COMAT_DEFAULT_MODEL: halfcheetah-medium  # /readyz waits for it; an empty registry gets the bundled model
    COMAT_REGISTRY_TIMEOUT_S: "5"  # a plan waits at most this long for the index before 503 registry_unavailable
    COMAT_ADMIN_TOKEN: ${COMAT_ADMIN_TOKEN:-comat-dev-admin}  # PUT /v1/models/NAME/aliases/ALIAS
  depends_on:
    postgres:
      condition: service_healthy
    bucket:
      condition: service_completed_successfully
  healthcheck:  # ready: the registry answers and the default model is loaded
    test: ["CMD", "python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4).status != 200)"]
    interval: 10s
    timeout: 5s
    start_period: 60s
    retries: 3
  restart: unless-stopped

services:
  postgres:
    image: postgres:17-alpine
    environment:
      POSTGRES_USER: comat
      POSTGRES_PASSWORD: ${COMAT_DB_PASSWORD:-comat-dev-password}
      POSTGRES_DB: comat
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U comat -d comat"]
      interval: 2s
      timeout: 5s
      retries: 30
    restart: unless-stopped

  s3:
    image: chrislusf/seaweedfs:4.48
    environment:
      S3_ACCESS_KEY: ${COMAT_S3_ACCESS_KEY:-comat}
      S3_SECRET_KEY: ${COMAT_S3_SECRET_KEY:-comat-dev-secret}
    # one identity allowed everything, written from the environment, then master, volume, filer and S3 gateway in
    # one process ($$: a dollar for the shell, not for compose)
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        printf '{"identities": [{"name": "comat", "credentials": [{"accessKey": "%s", "secretKey": "%s"}],
        "actions": ["Admin", "Read", "Write", "List", "Tagging"]}]}' "$$S3_ACCESS_KEY" "$$S3_SECRET_KEY" > /tmp/s3.json
        && exec weed server -dir=/data -ip=s3 -ip.bind=0.0.0.0 -s3 -s3.port=8333 -s3.config=/tmp/s3.json
        -master.telemetry=false
    volumes:
      - s3data:/data
    healthcheck:
      test: ["CMD", "wget", "-q", "-O", "/dev/null", "http://127.0.0.1:8333/healthz"]
      interval: 2s
      timeout: 5s
      retries: 60
    restart: unless-stopped

  bucket:
    image: comat:local
    build:
      context: ..
      dockerfile: Dockerfile
    environment: *registry-env
    depends_on:
      s3:
        condition: service_healthy
    command:
      - python
      - -c
      - |
        import time, boto3, botocore.exceptions as e
        s3 = boto3.client("s3")
        for attempt in range(60):
            try:
                s3.create_bucket(Bucket="comat")
                print("created bucket comat")
                break
            except e.ClientError as exc:
                if exc.response["Error"]["Code"] in ("BucketAlreadyOwnedByYou", "BucketAlreadyExists"):
                    print("bucket comat exists")
                    break
                raise
            except (e.EndpointConnectionError, e.ConnectionClosedError):
                time.sleep(1)
        else:
            raise SystemExit("the S3 gateway never answered")
    restart: "no"

  replica-a:
    <<: *replica
    volumes:
      - replica-a-home:/home/comat/.comat

  replica-b:
    <<: *replica
    volumes:
      - replica-b-home:/home/comat/.comat

  proxy:
    image: nginx:1.27-alpine
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "8000:8000"    # REST
      - "50051:50051"  # gRPC
    depends_on:
      replica-a:
        condition: service_healthy
      replica-b:
        condition: service_healthy
    restart: unless-stopped

  cli:
    image: comat:local
    build:
      context: ..
      dockerfile: Dockerfile
    profiles: ["cli"]  # only for `docker compose run --rm cli ...`
    environment:
      <<: *registry-env
      COMAT_HOME: /tmp/comat-cli  # its own blob cache, thrown away with the container
    volumes:
      - ../runs:/runs:ro  # artifacts to publish
    working_dir: /tmp
    command: ["comat", "registry", "list"]

volumes:
  pgdata:
  s3data:
  replica-a-home:
  replica-b-home:
