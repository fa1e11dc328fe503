# The secured profile for compose: TLS on every link, a login per service, a deny-by-default ACL.
# Make the profile first (new passwords, a private CA and the router's certificate):
#
#   tokensteer secure-init secure --namespace default [--host <router's name or IP>]
#   docker compose -f compose.yaml -f compose.secure.yaml up
#
# The router reads secure/router.json5 (its ACL, user dictionary and TLS files); each service logs
# in with its own secure/<service>.env and trusts only secure/ca.pem. See docs/security.md.

x-secure-env: &secure-env
  TOKENSTEER_ZENOH__CONNECT: '["tls/router:7447"]'
  TOKENSTEER_ZENOH__TLS_ROOT_CA: /secure/ca.pem

x-secure-files: &secure-files
  - ${TOKENSTEER_SECURE_DIR:-./secure}:/secure:ro

services:
  router:
    command: ["-c", "/secure/router.json5"]
    volumes: *secure-files

  kinematics:
    env_file: ["${TOKENSTEER_SECURE_DIR:-./secure}/kinematics.env"]
    environment: *secure-env
    volumes: *secure-files

  intent:
    env_file: ["${TOKENSTEER_SECURE_DIR:-./secure}/intent.env"]
    environment: *secure-env
    volumes: *secure-files

  policy:
    env_file: ["${TOKENSTEER_SECURE_DIR:-./secure}/policy.env"]
    environment: *secure-env
    volumes: *secure-files

  sim:
    env_file: ["${TOKENSTEER_SECURE_DIR:-./secure}/sim.env"]
    environment: *secure-env
    volumes: *secure-files
