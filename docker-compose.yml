# skytow under docker compose: a Zenoh router and one container per node, all clients of the
# router (no multicast), and an orchestrator that runs the scenario and writes ./runs/<run-id>/.
#
#   docker compose run --build --rm orchestrator
#
# runs the paper's comparison (both initial conditions, offline then online) and returns the
# orchestrator's exit status (README, "Exit status": 3 when a node died, 4 when a strategy
# diverged). Plain `docker compose up --build` runs the same and ends by itself when it is done.
# Secure with no prior step: the first start generates one password per service into the
# `secrets` volume (the `secrets` service), the router checks every client's password
# and lets each node put only on its own streams, and each node service runs as a user of its
# own that can read only its own secret file. `docker compose down -v` drops them (new ones on
# the next start); docker-compose.secure.yml takes them from a host folder instead.
# Variables (shell or .env):
#   SKYTOW_STRATEGY   both (default) | offline | online
#   SKYTOW_SCENARIO   a scenario file inside the image, e.g. scenarios/paper-far-offline.toml
#                     (default: the paper's two scenarios)
#   SKYTOW_RUN_ARGS   more `skytow run` options, e.g. an impaired network:
#                     "--latency-ms 20 --jitter-ms 10 --loss 0.2"
#   SKYTOW_RUN_ID     the run id and results folder name (default compose; replaced by the next run)
# Offline agents alone, no planner service:
#   SKYTOW_STRATEGY=offline docker compose up --scale planner=0 --abort-on-container-exit --exit-code-from orchestrator
#
# The node services take everything (scenario, strategy, gain, clock) from the orchestrator
# over Zenoh (orchestrator/external.py) and serve each part of the run in turn, so their
# commands never change. The results belong to the owner of ./docker-compose.yml (the user
# who cloned the project): the orchestrator runs as that user.

x-node: &node
  image: skytow:local
  build: .
  environment: &node-env
    SKYTOW_ZENOH_ROUTER: tcp/router:7447
    SKYTOW_ORCHESTRATOR_EXIT_FILE: /control/orchestrator-exit
    PYTHONUNBUFFERED: "1"
  depends_on: &node-deps
    secrets:
      condition: service_healthy
    router:
      condition: service_started
  volumes: &node-volumes
    - secrets:/secrets:ro
    - control:/control:ro
  init: true
  restart: "no"

services:
  # As root: one password per service into the secrets volume (kept if there), each file
  # readable by its service's user only; the results folder and the control volume handed to
  # the owner of the checkout. Then it waits for the run's end, like the router: a one-shot
  # container's exit would stop everything under --abort-on-container-exit (Compose 2.40 did
  # so with --scale planner=0). The others start once it is healthy (its work done).
  secrets:
    image: skytow:local
    build: .
    user: root
    command:
      - sh
      - -c
      - >-
        rm -f /control/secrets-ready;
        owner="$$(stat -c %u:%g /project/docker-compose.yml)"; chown "$$owner" /control;
        if [ "$$(stat -c %u /runs)" = 0 ]; then chown "$$owner" /runs; fi;
        skytow access /secrets --compose-volume --owner "$$(stat -c %u:%g /runs)" && touch /control/secrets-ready
        && until [ /control/orchestrator-exit -nt /control/secrets-ready ]; do sleep 0.2; done;
        touch /control/secrets-gone
    healthcheck:
      test: ["CMD", "test", "-e", "/control/secrets-ready"]
      interval: 1s
      timeout: 5s
      retries: 120
    volumes:
      - secrets:/secrets
      - control:/control
      - ./runs:/runs
      - ./docker-compose.yml:/project/docker-compose.yml:ro
    init: true
    restart: "no"

  router:
    image: eclipse/zenoh:1.10.2
    # zenohd with the generated config; the loop ends the router once the orchestrator has
    # written its exit status (so a plain `docker compose up` ends; the orchestrator writes it
    # once the node services have left, and exits once the router has). An exit status older
    # than the router (an earlier run's) does not count.
    entrypoint:
      - /bin/sh
      - -c
      - >-
        until [ -e "$${SKYTOW_ROUTER_CONFIG}" ]; do sleep 1; done;
        touch /tmp/started; /zenohd -c "$${SKYTOW_ROUTER_CONFIG}" & pid=$$!;
        trap 'kill $$pid; wait $$pid; exit 0' TERM INT;
        while [ ! /control/orchestrator-exit -nt /tmp/started ]; do sleep 1 & wait $$!; done;
        kill $$pid; wait $$pid; exit 0
    environment:
      SKYTOW_ROUTER_CONFIG: /secrets/router/zenoh-router.json5
    # Not `depends_on: secrets`: it waits for its configuration itself (the secrets service
    # replaces each file atomically).
    volumes:
      - secrets:/secrets:ro
      - control:/control:ro
    init: true
    restart: "no"

  plant:
    <<: *node
    user: "10001:10001"
    environment:
      <<: *node-env
      SKYTOW_ZENOH_CREDENTIALS_FILE: /secrets/plant.env
    command: skytow node plant --external --run-id ${SKYTOW_RUN_ID:-compose}

  sensor:
    <<: *node
    user: "10002:10002"
    environment:
      <<: *node-env
      SKYTOW_ZENOH_CREDENTIALS_FILE: /secrets/sensor.env
    command: skytow node sensor --external --run-id ${SKYTOW_RUN_ID:-compose}

  agent-1:
    <<: *node
    user: "10004:10004"
    environment:
      <<: *node-env
      SKYTOW_ZENOH_CREDENTIALS_FILE: /secrets/agent-1.env
    command: skytow node agent --index 1 --external --run-id ${SKYTOW_RUN_ID:-compose}

  agent-2:
    <<: *node
    user: "10005:10005"
    environment:
      <<: *node-env
      SKYTOW_ZENOH_CREDENTIALS_FILE: /secrets/agent-2.env
    command: skytow node agent --index 2 --external --run-id ${SKYTOW_RUN_ID:-compose}

  agent-3:
    <<: *node
    user: "10006:10006"
    environment:
      <<: *node-env
      SKYTOW_ZENOH_CREDENTIALS_FILE: /secrets/agent-3.env
    command: skytow node agent --index 3 --external --run-id ${SKYTOW_RUN_ID:-compose}

  planner:
    <<: *node
    user: "10003:10003"
    environment:
      <<: *node-env
      SKYTOW_ZENOH_CREDENTIALS_FILE: /secrets/planner.env
    command: skytow node planner --external --run-id ${SKYTOW_RUN_ID:-compose}

  orchestrator:
    <<: *node
    # Started as root only to become the owner of ./runs (setpriv), so its results are yours.
    user: root
    environment:
      <<: *node-env
      SKYTOW_ZENOH_CREDENTIALS_FILE: /secrets/orchestrator.env
      SKYTOW_OUT_AS: ./runs
      MPLCONFIGDIR: /tmp/matplotlib
    depends_on:
      <<: *node-deps
      plant:
        condition: service_started
      sensor:
        condition: service_started
      agent-1:
        condition: service_started
      agent-2:
        condition: service_started
      agent-3:
        condition: service_started
      planner:
        condition: service_started
    # exec: skytow itself is tini's child, so SIGTERM and Ctrl-C reach it and it writes its
    # summary; it writes its exit status to /control for the router's loop and the nodes.
    command:
      - sh
      - -c
      - >-
        exec setpriv --reuid="$$(stat -c %u /runs)" --regid="$$(stat -c %g /runs)" --clear-groups
        skytow run --external-nodes --run-id ${SKYTOW_RUN_ID:-compose} --out /runs
        --exit-file /control/orchestrator-exit
        --strategy ${SKYTOW_STRATEGY:-both} ${SKYTOW_RUN_ARGS:-} ${SKYTOW_SCENARIO:-}
    volumes:
      - secrets:/secrets:ro
      - control:/control
      - ./runs:/runs

  # Optional, profile "dask" (not started otherwise): a Dask scheduler, workers and a sweep
  # on them (docs/robustness.md, "Sweeps at scale"). Each run of the sweep is a `skytow run`
  # (authenticated, with its own local Zenoh session) inside the worker container that takes
  # it, on node processes the worker keeps for the sweep's later runs; the workers write
  # the runs' folders into ./runs, where the sweep service reads nothing back (the rows come
  # over Dask) but the folders stay for a closer look.
  # Name the sweep service: a bare `up` would start the deployment's services beside it.
  #   docker compose --profile dask up --build --scale dask-worker=2 --exit-code-from sweep sweep
  #   SKYTOW_SWEEP_ARGS="--latency-ms 0,10,20 --loss 0,0.3 --seeds 5" docker compose --profile dask up ... sweep
  dask-scheduler:
    image: skytow:local
    build: .
    profiles: ["dask"]
    command: ["dask", "scheduler", "--host", "0.0.0.0", "--port", "8786", "--no-dashboard"]
    init: true
    restart: "no"

  dask-worker:
    image: skytow:local
    profiles: ["dask"]
    depends_on:
      dask-scheduler:
        condition: service_started
    # One run at a time per worker; no nanny: the runs' node processes are children of the
    # worker process itself. It leaves when the scheduler has been gone for a minute.
    # As the owner of ./runs (setpriv, as the orchestrator service does), so the runs are
    # yours; a ./runs that Docker made (root's) is first given to the checkout's owner, as the
    # secrets service does for the deployment.
    command:
      - sh
      - -c
      - >-
        owner="$$(stat -c %u:%g /project/docker-compose.yml)";
        if [ "$$(stat -c %u /runs)" = 0 ]; then chown "$$owner" /runs; fi;
        exec setpriv --reuid="$$(stat -c %u /runs)" --regid="$$(stat -c %g /runs)" --clear-groups
        dask worker tcp://dask-scheduler:8786 --nthreads 1 --no-nanny --no-dashboard --death-timeout 60
    user: root
    environment:
      MPLCONFIGDIR: /tmp/matplotlib
    volumes:
      - ./runs:/runs
      - ./docker-compose.yml:/project/docker-compose.yml:ro
    init: true
    restart: "no"

  sweep:
    image: skytow:local
    profiles: ["dask"]
    user: root
    depends_on:
      dask-worker:
        condition: service_started
    environment:
      MPLCONFIGDIR: /tmp/matplotlib
    command:
      - sh
      - -c
      - >-
        owner="$$(stat -c %u:%g /project/docker-compose.yml)";
        if [ "$$(stat -c %u /runs)" = 0 ]; then chown "$$owner" /runs; fi;
        exec setpriv --reuid="$$(stat -c %u /runs)" --regid="$$(stat -c %g /runs)" --clear-groups
        skytow sweep ${SKYTOW_SWEEP_SCENARIO:-scenarios/paper-far-online.toml}
        ${SKYTOW_SWEEP_ARGS:---latency-ms 0,10 --loss 0,0.3 --seeds 2}
        --scheduler tcp://dask-scheduler:8786 --out /runs
    volumes:
      - ./runs:/runs
      - ./docker-compose.yml:/project/docker-compose.yml:ro
    init: true
    restart: "no"

  # Optional, profile "ros2" (docs/ros2.md): a plain Zenoh router on port 7447 of this host,
  # where ROS 2 nodes on rmw_zenoh (RMW_IMPLEMENTATION=rmw_zenoh_cpp, their router, rmw_zenohd,
  # replaced by this one or connected to it) find the run's streams as ROS 2 topics, and a
  # run with the ROS 2 bridge on it. The run is one container (its node processes inside,
  # authenticated on their own listener; the bridge its own user there), wall time by default
  # so that a ROS user sees it live, the results in ./runs. Name the ros2 service:
  #   docker compose --profile ros2 up --build ros2
  #   SKYTOW_ROS2_ARGS="scenarios/paper-far-online.toml --strategy online --periods 6000" docker compose --profile ros2 up ros2
  ros2-router:
    image: eclipse/zenoh:1.10.2
    profiles: ["ros2"]
    entrypoint: ["/zenohd", "--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting"]
    ports:
      - "7447:7447"
    init: true
    restart: "no"

  ros2:
    image: skytow:local
    build: .
    profiles: ["ros2"]
    user: root
    depends_on:
      ros2-router:
        condition: service_started
    environment:
      MPLCONFIGDIR: /tmp/matplotlib
      ROS_DOMAIN_ID: ${ROS_DOMAIN_ID:-0}
    command:
      - sh
      - -c
      - >-
        owner="$$(stat -c %u:%g /project/docker-compose.yml)";
        if [ "$$(stat -c %u /runs)" = 0 ]; then chown "$$owner" /runs; fi;
        exec setpriv --reuid="$$(stat -c %u /runs)" --regid="$$(stat -c %g /runs)" --clear-groups
        skytow run --ros2 --ros2-router tcp/ros2-router:7447 --out /runs --record-bus
        ${SKYTOW_ROS2_ARGS:-scenarios/paper-far-online.toml --strategy online --clock wall --periods 3000}
    volumes:
      - ./runs:/runs
      - ./docker-compose.yml:/project/docker-compose.yml:ro
    init: true
    restart: "no"

volumes:
  control:
  secrets:
