# dfd on one host: a Zenoh router, the learner and any number of workers. The learner and the
# workers are Zenoh clients of the router (multicast scouting does not cross Docker networks).
#
#   docker compose up -d --build --scale worker=8
#   docker compose logs -f learner
#   docker compose restart learner      # resumes from the checkpoint in the dfd-runs volume
#   docker compose down                 # keeps the volume; `down -v` deletes the runs
#
# Options are DFD_* variables: the ones listed without a value below are taken from the shell
# or from an .env file next to this file when set there, else the CLI's default applies, e.g.
#   DFD_RUN_ID=walker-fd DFD_ENV=Walker2d-v5 DFD_METHOD=fd docker compose up -d --scale worker=8
# Workers on other hosts join through the router's published port: set
# ROUTER_PUBLISH=0.0.0.0:7447 and run `dfd-worker --connect tcp/THIS_HOST:7447` there
# (deploy/README.md, also for the TLS configuration).
name: dfd

x-dfd-service: &dfd-service
  image: dfd:0.1.0
  build:
    context: .
  # The shared noise table (256 MiB) lives in /dev/shm; Docker's default is 64 MiB.
  shm_size: 1gb
  restart: on-failure
  depends_on:
    router:
      condition: service_started

x-run-env: &run-env
  DFD_MODE: client
  DFD_CONNECT: tcp/router:7447
  DFD_RUN_ID: ${DFD_RUN_ID:-hopper-dfd}
  DFD_ZENOH_CONFIG:

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["-c", "/etc/zenoh/router.json5"]
    volumes:
      - type: bind
        source: ./deploy/zenoh/router.json5
        target: /etc/zenoh/router.json5
        read_only: true
    ports:
      # Loopback only by default; 0.0.0.0:7447 lets workers on other hosts in.
      - "${ROUTER_PUBLISH:-127.0.0.1:7447}:7447"
    environment:
      RUST_LOG: info
    init: true
    restart: unless-stopped

  learner:
    <<: *dfd-service
    command: ["dfd-learner", "serve"]
    environment:
      <<: *run-env
      DFD_RUN_DIR: /var/lib/dfd/runs/${DFD_RUN_ID:-hopper-dfd}
      # Continue from the run directory's checkpoint when there is one (a new run starts when
      # there is none), so that a restarted container carries on with the same run.
      DFD_RESUME: "true"
      DFD_ENV:
      DFD_METHOD:
      DFD_SEED:
      DFD_TOTAL_TIMESTEPS:
      DFD_BATCH_SIZE:
      DFD_SIGMA:
      DFD_LR:
      DFD_OPTIMIZER:
      DFD_MAX_STALENESS:
      DFD_POLICY:
      DFD_HIDDEN:
      DFD_EVAL_EPISODES:
      DFD_EVAL_EVERY:
      DFD_NOISE_SIZE:
    volumes:
      - dfd-runs:/var/lib/dfd
    # Time to write a last checkpoint after the stop signal.
    stop_grace_period: 30s

  worker:
    <<: *dfd-service
    command: ["dfd-worker"]
    # A learner that stops (even for `docker compose restart learner`) tells its workers the run
    # is over and they exit 0; restarting them anyway lets them wait for the resumed learner.
    restart: unless-stopped
    environment:
      <<: *run-env
      # one rollout process per container unless set (`dfd-worker` alone takes one per CPU)
      DFD_WORKERS: ${DFD_WORKERS:-1}
      DFD_ENVS_PER_WORKER:

volumes:
  dfd-runs:
