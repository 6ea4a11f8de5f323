# The cdpr6 system (`[system] kind = "cdpr6"`, docs/systems.md) under docker compose: an
# override of docker-compose.yml that adds its agents agent-4..6 (the base file has
# agent-1..3, the Fly-Crane's), one service each, and tells the secrets service to write their
# credentials and access rules (`skytow access --system cdpr6`, through SKYTOW_SYSTEM).
# Written by `skytow access --system cdpr6 --compose-override` (orchestrator/external.py):
# regenerate it, do not edit it.
#
#   SKYTOW_SCENARIO=scenarios/cdpr6-far.toml docker compose -f docker-compose.yml -f docker-compose.cdpr6.yml run --build --rm orchestrator
#
# Each agent service is the base file's agent-3 but for its index, its own user (10003 + i,
# orchestrator/external.py service_uid) and its own secret file; the orchestrator waits for
# them as for the others. A secrets volume written for the Fly-Crane is completed (the new
# agents get new passwords, the others are kept). With the secrets in a host folder
# (docker-compose.secure.yml) this file is not enough: that override gives agent-1..3 their env
# files only.

x-cdpr6-agent: &cdpr6-agent
  image: skytow:local
  depends_on:
    secrets:
      condition: service_healthy
    router:
      condition: service_started
  volumes:
    - secrets:/secrets:ro
    - control:/control:ro
  init: true
  restart: "no"

services:
  secrets:
    environment:
      SKYTOW_SYSTEM: cdpr6

  # The router reads its configuration once: from a volume written for the Fly-Crane it would
  # start before the secrets service has added agent-4..6 and refuse them. So here it waits for
  # the secrets service of this run (the base file's router does not, and needs not).
  router:
    depends_on:
      secrets:
        condition: service_healthy

  agent-4:
    <<: *cdpr6-agent
    user: "10007:10007"
    environment:
      SKYTOW_ZENOH_ROUTER: tcp/router:7447
      SKYTOW_ORCHESTRATOR_EXIT_FILE: /control/orchestrator-exit
      PYTHONUNBUFFERED: "1"
      SKYTOW_ZENOH_CREDENTIALS_FILE: /secrets/agent-4.env
    command: skytow node agent --index 4 --external --run-id ${SKYTOW_RUN_ID:-compose}

  agent-5:
    <<: *cdpr6-agent
    user: "10008:10008"
    environment:
      SKYTOW_ZENOH_ROUTER: tcp/router:7447
      SKYTOW_ORCHESTRATOR_EXIT_FILE: /control/orchestrator-exit
      PYTHONUNBUFFERED: "1"
      SKYTOW_ZENOH_CREDENTIALS_FILE: /secrets/agent-5.env
    command: skytow node agent --index 5 --external --run-id ${SKYTOW_RUN_ID:-compose}

  agent-6:
    <<: *cdpr6-agent
    user: "10009:10009"
    environment:
      SKYTOW_ZENOH_ROUTER: tcp/router:7447
      SKYTOW_ORCHESTRATOR_EXIT_FILE: /control/orchestrator-exit
      PYTHONUNBUFFERED: "1"
      SKYTOW_ZENOH_CREDENTIALS_FILE: /secrets/agent-6.env
    command: skytow node agent --index 6 --external --run-id ${SKYTOW_RUN_ID:-compose}

  orchestrator:
    depends_on:
      agent-4:
        condition: service_started
      agent-5:
        condition: service_started
      agent-6:
        condition: service_started
