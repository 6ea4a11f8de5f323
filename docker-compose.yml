# skytow under docker compose: a Zenoh router and one container per node, all clients of the
# router (no multicast), and an orchestrator that runs the scenario and writes ./runs/<run-id>/.
#
#   docker compose up --build --abort-on-container-exit --exit-code-from orchestrator
#
# runs the paper's comparison (both initial conditions, offline then online) and returns the
# orchestrator's exit status; plain `docker compose up` also ends by itself when it is done.
# Variables (shell or .env):
#   SKYTOW_STRATEGY   both (default) | offline | online
#   SKYTOW_SCENARIO   a scenario file inside the image, e.g. scenarios/paper-far-offline.toml
#                     (default: the paper's two scenarios)
#   SKYTOW_RUN_ARGS   more `skytow run` options, e.g. an impaired network:
#                     "--latency-ms 20 --jitter-ms 10 --loss 0.2"
#   SKYTOW_RUN_ID     the run id and results folder name (default compose)
# Offline agents alone, no planner service:
#   SKYTOW_STRATEGY=offline docker compose up --scale planner=0 --abort-on-container-exit --exit-code-from orchestrator
#
# With Zenoh authentication and access control (the router checks every client's password
# and lets each node put only on its own streams): `skytow access`, then add
# `-f docker-compose.yml -f docker-compose.secure.yml` to the commands above (that file says more).
#
# The node services take everything (scenario, strategy, gain, clock) from the orchestrator
# over Zenoh (orchestrator/external.py) and serve each part of the run in turn, so their
# commands never change.

x-node: &node
  image: skytow:local
  build: .
  environment: &node-env
    SKYTOW_ZENOH_ROUTER: tcp/router:7447
    PYTHONUNBUFFERED: "1"
  depends_on:
    - router
  init: true
  restart: "no"

services:
  router:
    image: eclipse/zenoh:1.10.2
    # zenohd with our config; the shell loop ends the router once the orchestrator has
    # written its exit status (so a plain `docker compose up` ends), after the nodes left.
    entrypoint:
      - /bin/sh
      - -c
      - >-
        rm -f /control/orchestrator-exit;
        /zenohd -c /etc/zenoh/router.json5 &
        while [ ! -e /control/orchestrator-exit ]; do sleep 1; done;
        sleep 5; kill $$!; exit 0
    volumes:
      - ./deploy/zenoh-router.json5:/etc/zenoh/router.json5:ro
      - control:/control
    init: true
    restart: "no"

  plant:
    <<: *node
    command: skytow node plant --external --run-id ${SKYTOW_RUN_ID:-compose}

  sensor:
    <<: *node
    command: skytow node sensor --external --run-id ${SKYTOW_RUN_ID:-compose}

  agent-1:
    <<: *node
    command: skytow node agent --index 1 --external --run-id ${SKYTOW_RUN_ID:-compose}

  agent-2:
    <<: *node
    command: skytow node agent --index 2 --external --run-id ${SKYTOW_RUN_ID:-compose}

  agent-3:
    <<: *node
    command: skytow node agent --index 3 --external --run-id ${SKYTOW_RUN_ID:-compose}

  planner:
    <<: *node
    command: skytow node planner --external --run-id ${SKYTOW_RUN_ID:-compose}

  orchestrator:
    <<: *node
    environment:
      <<: *node-env
      MPLCONFIGDIR: /tmp/matplotlib
    # Its exit status goes to /control for the router's loop, then becomes the container's.
    command:
      - sh
      - -c
      - >-
        skytow run --external-nodes --run-id ${SKYTOW_RUN_ID:-compose} --out /runs
        --strategy ${SKYTOW_STRATEGY:-both} ${SKYTOW_RUN_ARGS:-} ${SKYTOW_SCENARIO:-};
        status=$$?; echo $$status > /control/orchestrator-exit; exit $$status
    volumes:
      - ./runs:/runs
      - control:/control

volumes:
  control:
