# passive-rl on docker compose: a Ray cluster (head + scalable workers), a training run on it,
# the policy server serving the run's checkpoint, the 1 kHz control process, a Rerun viewer.
#
#   docker compose build
#   docker compose up -d ray-head && docker compose up -d --scale ray-worker=2 ray-worker
#   docker compose up training              # passive-rl train as a Ray job on the head
#     (a second run refuses the existing /app/runs/compose; continue it with
#      docker compose run --rm training ray job submit --address http://ray-head:8265 \
#        -- passive-rl train --resume /app/runs/compose)
#   passive-rl deploy keygen --out runs/deploy.key          # once, on the host (mode 0600)
#   docker compose up policy-server controller rerun-viewer
#   docker compose --profile zenoh up -d zenoh-router      # optional Zenoh router
#
# The training service submits through the Ray Jobs API (the driver runs on the head, where
# the job supervisor starts it; Ray documents Ray Client's limits for long ML jobs). Its default
# config, eb8 at 30,000 env steps, is one that learns (docs/results/). Every published port
# binds 127.0.0.1 only: the Ray dashboard / Jobs API (8265), GCS (6379) and Ray Client (10001)
# have no authentication. Inside the compose network the services reach
# each other by name (ray-head, policy-server, rerun-viewer). A sweep as a Ray job from the
# host: ray job submit --address http://127.0.0.1:8265 -- passive-rl sweep --out /app/runs/sweep
# (the image already holds the project, so no --working-dir is needed).
#
# policy-server and controller sign and check every observation and action with the deployment
# key, a compose secret (mounted read-only at /run/secrets/deploy_key; the file on the host must
# be mode 0600, or both refuse it). Its default place, runs/deploy.key, is kept out of git and of
# the image's build context; DEPLOY_KEY_FILE=/path/to/key points elsewhere. The services run as
# the image's user rl, uid 1000, and compose mounts the file with its owner from the host: a
# key made by another uid is unreadable there (sudo chown 1000 runs/deploy.key).

name: passive-rl

x-passive-rl: &passive-rl
  image: passive-rl:latest
  build: .
  volumes:
    - runs:/app/runs
  environment:
    RAY_USAGE_STATS_ENABLED: "0"

services:
  ray-head:
    <<: *passive-rl
    command:
      - ray
      - start
      - --head
      - --port=6379
      - --dashboard-host=0.0.0.0
      - --dashboard-port=8265
      - --ray-client-server-port=10001
      - --num-cpus=${RAY_HEAD_CPUS:-2}
      - --block
    ports:
      - "127.0.0.1:8265:8265"
      - "127.0.0.1:6379:6379"
      - "127.0.0.1:10001:10001"
    shm_size: 2gb
    healthcheck:
      test: ["CMD", "ray", "status"]
      interval: 5s
      timeout: 10s
      retries: 30

  ray-worker:  # docker compose up --scale ray-worker=N (no fixed name, no published ports)
    <<: *passive-rl
    command:
      - ray
      - start
      - --address=ray-head:6379
      - --num-cpus=${RAY_WORKER_CPUS:-2}
      - --block
    shm_size: 2gb
    depends_on:
      ray-head:
        condition: service_healthy

  training:  # a Ray job on the head: its driver runs there, its log streams back here
    <<: *passive-rl
    command:
      - ray
      - job
      - submit
      - --address
      - http://ray-head:8265
      - --
      - passive-rl
      - train
      - --config
      - ${TRAIN_CONFIG:-eb8}
      - --actors
      - ${TRAIN_ACTORS:-1}
      - --env-steps
      - ${TRAIN_ENV_STEPS:-30000}
      - --out
      - /app/runs/compose
      - --no-progress
    depends_on:
      ray-head:
        condition: service_healthy

  policy-server:
    <<: *passive-rl
    command:
      - passive-rl
      - serve
      - --checkpoint
      - /app/runs/compose/checkpoint
      - --endpoint
      - tcp/0.0.0.0:7447  # inside the compose network only: not published
      - --allow-remote  # the controller is another container
      - --key
      - /run/secrets/deploy_key
    secrets:
      - deploy_key
    expose:
      - "7447"
    # No depends_on training (up would re-run a finished training, which then refuses the
    # existing run): serve exits 2 while the checkpoint is missing and is restarted until the
    # training service has written it; then it hot-reloads newer checkpoints (--reload-s).
    restart: on-failure

  controller:
    <<: *passive-rl
    command:
      - passive-rl
      - control
      - --layer
      - "on"
      - --endpoint
      - tcp/policy-server:7447
      - --duration
      - ${CONTROL_DURATION:-60}
      - --rerun
      - save:/app/runs/compose/control.rrd
      - --summary
      - /app/runs/compose/control.json
      - --allow-remote  # the server is another container
      - --key
      - /run/secrets/deploy_key
    secrets:
      - deploy_key
    depends_on:
      policy-server:
        condition: service_started

  rerun-viewer:  # web viewer on http://127.0.0.1:9090, gRPC proxy on 127.0.0.1:9876
    <<: *passive-rl
    command:
      - rerun
      - --serve-web
      - --bind
      - 0.0.0.0
      - --port
      - "9876"
      - --web-viewer-port
      - "9090"
    ports:
      - "127.0.0.1:9090:9090"
      - "127.0.0.1:9876:9876"

  # Optional: docker compose --profile zenoh up zenoh-router. Neither serve nor controller uses
  # it by default; a router forwards any peer's messages (the key still decides what is applied,
  # but Zenoh's per-peer rate limits then see the router as one peer).
  zenoh-router:
    image: eclipse/zenoh:1.10.2  # the eclipse-zenoh version the project uses
    profiles: ["zenoh"]
    command: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "127.0.0.1:7447:7447"

volumes:
  runs:

secrets:
  deploy_key:
    file: ${DEPLOY_KEY_FILE:-./runs/deploy.key}
