# tokensteer services around a Zenoh router.
#
# This file is the single source of truth for how each service is started: `tokensteer up`
# reads the `command` and `environment` of every service labelled `tokensteer.service` and runs
# them as local processes (with a private Python router on loopback instead of `router`), while
# `docker compose up` runs the same commands in containers.
#
#   docker compose up                                    # CPU everywhere
#   docker compose -f compose.yaml -f compose.gpu.yaml up # the policy gets an NVIDIA GPU
#
# Settings are environment variables (TOKENSTEER_*, nested Zenoh ones TOKENSTEER_ZENOH__*).

x-service-env: &service-env
  TOKENSTEER_NAMESPACE: ${TOKENSTEER_NAMESPACE:-default}
  TOKENSTEER_ZENOH__MODE: client
  TOKENSTEER_ZENOH__CONNECT: '["tcp/router:7447"]'
  OMP_NUM_THREADS: "1"

services:
  router:
    image: eclipse/zenoh:1.10.2
    command: ["--no-multicast-scouting", "--listen", "tcp/0.0.0.0:7447"]
    ports: ["127.0.0.1:7447:7447"]
    restart: unless-stopped

  kinematics:
    build: {context: ., target: kinematics}
    command: ["python", "-m", "tokensteer_kinematics"]
    environment:
      <<: *service-env
    depends_on: [router]
    labels: {tokensteer.service: "true"}

  intent:
    build: {context: ., target: intent}
    command: ["python", "-m", "tokensteer_intent"]
    environment:
      <<: *service-env
      TOKENSTEER_INTENT_PLUGINS: ${TOKENSTEER_INTENT_PLUGINS:-none}  # containers have no keyboard
    depends_on: [router]
    labels: {tokensteer.service: "true"}

  policy:
    build: {context: ., target: policy}
    command: ["python", "-m", "tokensteer_policy"]
    environment:
      <<: *service-env
    depends_on: [router]
    labels: {tokensteer.service: "true"}

  sim:
    build: {context: ., target: sim}
    command: ["python", "-m", "tokensteer_sim"]
    environment:
      <<: *service-env
      MUJOCO_GL: egl
    depends_on: [router]
    labels: {tokensteer.service: "true"}
