# Overlay: a second robot (robot 1) on the same policy service — its own sim, intent and
# kinematics, addressed as robot 1 in the keys (docs/batching.md, "Many robots, one policy").
#   docker compose -f compose.yaml -f compose.robots.yaml up
# More robots: copy the three services with the next id. The policy batches the robots' decodes
# once TOKENSTEER_BATCH_WINDOW_S is above 0 (set below). `tokensteer up --sims N` does the same
# with local processes. (Written out, not `extends`: compose refuses to extend a service with
# depends_on.)

x-robot-1-env: &robot-1-env
  TOKENSTEER_NAMESPACE: ${TOKENSTEER_NAMESPACE:-default}
  TOKENSTEER_ZENOH__MODE: client
  TOKENSTEER_ZENOH__CONNECT: '["tcp/router:7447"]'
  OMP_NUM_THREADS: "1"
  TOKENSTEER_ROBOT: "1"

services:
  policy:
    environment:
      TOKENSTEER_BATCH_WINDOW_S: "0.005"

  kinematics-1:
    build: {context: ., target: kinematics}
    command: ["python", "-m", "tokensteer_kinematics"]
    environment:
      <<: *robot-1-env
    depends_on: [router]

  intent-1:
    build: {context: ., target: intent}
    command: ["python", "-m", "tokensteer_intent"]
    environment:
      <<: *robot-1-env
      TOKENSTEER_INTENT_PLUGINS: ${TOKENSTEER_INTENT_PLUGINS:-none}
    depends_on: [router]

  sim-1:
    build: {context: ., target: sim}
    command: ["python", "-m", "tokensteer_sim"]
    environment:
      <<: *robot-1-env
      MUJOCO_GL: egl
    depends_on: [router]
