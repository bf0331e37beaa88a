# The convoy fleet: one episode, a container per process. Started by `deploy/fleet up`
# (`convoy fleet up`), which builds what is missing, writes every variable below into
# docker-compose's environment (each service's settings are one JSON list of
# arguments, CONVOY_ARGS inside the container), scales `agent` to one replica per CAV,
# waits for the verdict and takes the fleet down. Compose file format 3.7, for
# docker-compose 1.29 and Docker Engine 20.10; images from deploy/build-images.
version: "3.7"

x-process: &process
  init: false
  restart: "no"
  stop_grace_period: 3s
  depends_on: [router]
  # uid 10001 (the images' user) when the fleet command runs as root, else its user:
  # the one who can read the service's certificate share (mode 0600) mounted at /tls.
  user: "${CONVOY_SERVICE_USER}"

services:
  # Zenoh's own router (a router-mode session of `convoy router`): every other service
  # is its client. Published on the host for `convoy fleet up` (and for a router of
  # agents on another host, with --router-address 0.0.0.0).
  router:
    image: convoy-coordinator:latest
    user: "${CONVOY_SERVICE_USER}"
    environment:
      CONVOY_ARGS: ${CONVOY_ROUTER_ARGS}
    volumes:
      - "${CONVOY_TLS_ROUTER}:/tls:ro"
    ports:
      - "${CONVOY_ROUTER_ADDRESS}:${CONVOY_ROUTER_PORT}:7447"
    restart: "no"
    stop_grace_period: 3s

  # SUMO and the lockstep loop; the referee. Answers the replicas' claims of CAV ids.
  bridge:
    <<: *process
    image: convoy-bridge:latest
    environment:
      CONVOY_ARGS: ${CONVOY_BRIDGE_ARGS}
    volumes:
      - "${CONVOY_TLS_BRIDGE}:/tls:ro"

  # The shared memory, its store on a named volume, seeded once from the host's.
  memory:
    <<: *process
    image: convoy-memory:latest
    environment:
      CONVOY_ARGS: ${CONVOY_MEMORY_ARGS}
    volumes:
      - memory:/store
      - "${CONVOY_MEMORY_SEED}:/seed/memory.redb:ro"
      - "${CONVOY_TLS_MEMORY}:/tls:ro"

  # `convoy run --deployed`: starts nothing, waits for the fleet on the bus, records
  # the run into the bind-mounted results folder (as the invoking user).
  coordinator:
    <<: *process
    image: convoy-coordinator:latest
    user: "${CONVOY_USER}"
    environment:
      CONVOY_ARGS: ${CONVOY_COORDINATOR_ARGS}
    volumes:
      - "${CONVOY_OUT}:/results"
      - "${CONVOY_REPLAY}:/inputs/replay.jsonl:ro"
      - "${CONVOY_CALIBRATION}:/inputs/calibration.json:ro"
      - "${CONVOY_TLS_COORDINATOR}:/tls:ro"

  # One CAV per replica (`--scale agent=N`): identical replicas, each claiming a free
  # CAV id of the run from the bridge (on a secure fleet with the enrolment
  # certificate, answered with the vehicle's, with which it reconnects). A model endpoint on the host is reachable as
  # host.docker.internal.
  agent:
    <<: *process
    image: convoy-agent:latest
    command: ["--claim"]
    environment:
      CONVOY_ARGS: ${CONVOY_AGENT_ARGS}
    extra_hosts:
      - "host.docker.internal:host-gateway"
    volumes:
      - "${CONVOY_REPLAY}:/inputs/replay.jsonl:ro"
      - "${CONVOY_CALIBRATION}:/inputs/calibration.json:ro"
      - "${CONVOY_TLS_AGENT}:/tls:ro"

volumes:
  memory:
    name: ${CONVOY_MEMORY_VOLUME}
