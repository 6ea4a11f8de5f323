# skytow under docker compose with the secrets kept in a host folder: an override of
# docker-compose.yml. The base file is secure already (its `secrets` service generates one
# password per service into a volume); this override is for keeping the secrets elsewhere, or
# rotating them by hand. Write them first (again with --new-passwords to rotate):
#
#   skytow access                      # -> deploy/secure/ (or: skytow access DIR, then
#                                      #    SKYTOW_ACCESS_DIR=DIR for the commands below)
#   docker compose -f docker-compose.yml -f docker-compose.secure.yml run --build --rm orchestrator
#
# (or COMPOSE_FILE=docker-compose.yml:docker-compose.secure.yml in .env, then plain
# `docker compose run ...`). The router then loads the generated config: every client must
# give a user and password from the auth dictionary, and deny-by-default rules let each node
# put only on its own streams (transport/access.py). Each service gets its own credentials
# from its env file (SKYTOW_ZENOH_USER, SKYTOW_ZENOH_PASSWORD), never on a command line; the
# dictionary is mounted into the router only. The generated folder holds secrets: it is
# git-ignored, and must stay out of the image (.dockerignore).

services:
  router:
    environment:
      SKYTOW_ROUTER_CONFIG: /etc/zenoh/router.json5
    volumes:
      - ${SKYTOW_ACCESS_DIR:-./deploy/secure}/zenoh-router.json5:/etc/zenoh/router.json5:ro
      - ${SKYTOW_ACCESS_DIR:-./deploy/secure}/auth.txt:/etc/zenoh/auth.txt:ro

  plant:
    env_file: ${SKYTOW_ACCESS_DIR:-./deploy/secure}/plant.env

  sensor:
    env_file: ${SKYTOW_ACCESS_DIR:-./deploy/secure}/sensor.env

  agent-1:
    env_file: ${SKYTOW_ACCESS_DIR:-./deploy/secure}/agent-1.env

  agent-2:
    env_file: ${SKYTOW_ACCESS_DIR:-./deploy/secure}/agent-2.env

  agent-3:
    env_file: ${SKYTOW_ACCESS_DIR:-./deploy/secure}/agent-3.env

  planner:
    env_file: ${SKYTOW_ACCESS_DIR:-./deploy/secure}/planner.env

  orchestrator:
    env_file: ${SKYTOW_ACCESS_DIR:-./deploy/secure}/orchestrator.env
