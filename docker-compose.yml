# H-SURF swarm simulation, one process per container, all on one fleet and one Zenoh router:
#   router    a Zenoh router embedded in Python (no zenohd), port 7447
#   emulator  the acoustic channel emulator: the water, every modem and the simulated vehicles
#   floater   the Floater's polled TDMA scheduler
#   agentN    one agent's controller (HEB Fencing, scenarios/compose.toml)
#
# Run (build once, then start; t = 0 of the simulation is 15 s from now):
#
#   HSURF_EPOCH=$(($(date +%s)+15)) docker compose up --build
#
# HSURF_EPOCH (required): the Unix time of simulated t = 0. Separate containers cannot be handed
#   one epoch at launch as `hsurf sim` does, so every service reads the same value from the
#   environment. Choose it far enough ahead for all containers to be up (15 s is ample); a
#   service that starts later joins at the current simulated time. Every docker compose command
#   interpolates the whole file, so stopping needs a value too: HSURF_EPOCH=0 docker compose down
# HSURF_TIME_SCALE (default 1): simulated seconds per wall second, the same for every service.
# HSURF_CLOCK (default scaled): `lockstep` runs every service on virtual time granted by the
#   emulator instead (deterministic, as fast as the CPUs allow; epoch and time scale are then
#   ignored, give HSURF_EPOCH=0): the emulator waits for the floater and every agent, runs the
#   scenario's duration_s and every service exits 0 at the end. docs/distributed.md.
# HSURF_FLEET (default sim): the <fleet> of every key, hsurf/<fleet>/...
#
# Access control: the one-shot `access` service writes, into the `zenoh` volume, a random password
#   per user and the router's default-deny ACL (`hsurf access --sim`, docs/operators.md): each
#   process authenticates as itself (`--zenoh-config /zenoh/<node>.json`) and may put and receive
#   only its role's keys; there is no anonymous access. Credentials for a dashboard on the host:
#   docker compose cp router:/zenoh/operator.json . (or viewer.json, recorder.json), then
#   hsurf monitor --connect tcp/127.0.0.1:7447 --fleet sim --zenoh-config operator.json
#   Every `up` writes new passwords (the router reads them at its start).
#
# Every client connects to the router by its service name (tcp/router:7447): multicast scouting
# does not cross a Docker bridge network. A restarted emulator starts a new simulated world; the
# floater and agents pick up from whatever they next hear.
#
# More agents: copy the agent3 block as agent4 with `--id 4` (ids 1..N, no gaps) and set
# `agents` in scenarios/compose.toml and the access service's `--agents` to N;
# tests/integration/test_compose.py checks they agree.
# Without Docker (one network namespace per service): docs/distributed.md.

name: hsurf

x-hsurf: &hsurf
  image: hsurf:local
  build:
    context: .
    dockerfile: Dockerfile
  init: true
  restart: on-failure
  stop_grace_period: 5s
  environment:
    PYTHONUNBUFFERED: "1"

# Every service but the router: the shared settings, and start once the router accepts connections
# (a Zenoh client exits with an error if it cannot reach its router when it opens).
x-hsurf-node: &hsurf-node
  <<: *hsurf
  volumes:
    - zenoh:/zenoh:ro
  depends_on:
    router:
      condition: service_healthy

services:
  # Users, passwords and the router's ACL (runs once, then exits). --agents: the agent services.
  access:
    <<: *hsurf
    restart: "no"
    command: [access, --sim, --out, /zenoh, --fleet, "${HSURF_FLEET:-sim}", --agents, "3",
              --listen, tcp/0.0.0.0:7447, --operator, operator, --viewer, viewer,
              --recorder, recorder]
    volumes:
      - zenoh:/zenoh

  router:
    <<: *hsurf
    command: [router, --listen, tcp/0.0.0.0:7447, --zenoh-config, /zenoh/router.json]
    volumes:
      - zenoh:/zenoh:ro
    depends_on:
      access:
        condition: service_completed_successfully
    ports:
      - "7447:7447"
    healthcheck:
      test: [CMD, python, -c, "import socket; socket.create_connection(('127.0.0.1', 7447), 1).close()"]
      interval: 2s
      timeout: 2s
      retries: 15
      start_period: 2s

  emulator:
    <<: *hsurf-node
    command: [emulator, scenarios/compose.toml, --connect, tcp/router:7447,
              --zenoh-config, /zenoh/emulator.json,
              --fleet, "${HSURF_FLEET:-sim}",
              --epoch, "${HSURF_EPOCH:?HSURF_EPOCH, the Unix time of simulated t = 0, is required}",
              --time-scale, "${HSURF_TIME_SCALE:-1}", --clock, "${HSURF_CLOCK:-scaled}"]

  floater:
    <<: *hsurf-node
    command: [floater, scenarios/compose.toml, --connect, tcp/router:7447,
              --zenoh-config, /zenoh/floater.json,
              --fleet, "${HSURF_FLEET:-sim}",
              --epoch, "${HSURF_EPOCH:?HSURF_EPOCH, the Unix time of simulated t = 0, is required}",
              --time-scale, "${HSURF_TIME_SCALE:-1}", --clock, "${HSURF_CLOCK:-scaled}"]

  agent1:
    <<: *hsurf-node
    command: [agent, scenarios/compose.toml, --id, "1", --connect, tcp/router:7447,
              --zenoh-config, /zenoh/agent1.json,
              --fleet, "${HSURF_FLEET:-sim}",
              --epoch, "${HSURF_EPOCH:?HSURF_EPOCH, the Unix time of simulated t = 0, is required}",
              --time-scale, "${HSURF_TIME_SCALE:-1}", --clock, "${HSURF_CLOCK:-scaled}"]

  agent2:
    <<: *hsurf-node
    command: [agent, scenarios/compose.toml, --id, "2", --connect, tcp/router:7447,
              --zenoh-config, /zenoh/agent2.json,
              --fleet, "${HSURF_FLEET:-sim}",
              --epoch, "${HSURF_EPOCH:?HSURF_EPOCH, the Unix time of simulated t = 0, is required}",
              --time-scale, "${HSURF_TIME_SCALE:-1}", --clock, "${HSURF_CLOCK:-scaled}"]

  # To add an agent, copy this block: rename it agent4, `--id, "4"`, `/zenoh/agent4.json`, and
  # raise `agents` (scenarios/compose.toml) and the access service's `--agents`.
  agent3:
    <<: *hsurf-node
    command: [agent, scenarios/compose.toml, --id, "3", --connect, tcp/router:7447,
              --zenoh-config, /zenoh/agent3.json,
              --fleet, "${HSURF_FLEET:-sim}",
              --epoch, "${HSURF_EPOCH:?HSURF_EPOCH, the Unix time of simulated t = 0, is required}",
              --time-scale, "${HSURF_TIME_SCALE:-1}", --clock, "${HSURF_CLOCK:-scaled}"]

volumes:
  zenoh:  # the credentials and the ACL, written by `access`, read-only to every other service
