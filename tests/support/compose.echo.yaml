# A one-service deployment for launcher tests (the echo service needs no heavy dependencies).
services:
  echo:
    command: ["python", "tests/support/echo_service.py"]
    environment:
      TOKENSTEER_ECHO_TO: echo-sink
    labels: {tokensteer.service: "true"}
