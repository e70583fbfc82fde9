# An unmodified policy server and the ReGuide proxy in front of it.
#   POLICY_IMAGE=my-openpi-server:latest docker compose -f docker/compose.yaml up
# Clients connect to ws://HOST:8001 instead of the policy server's port.
services:
  policy:
    image: ${POLICY_IMAGE:?set POLICY_IMAGE to the policy server image}
    expose:
      - "8000"
    # For a GPU policy server, uncomment:
    # deploy:
    #   resources:
    #     reservations:
    #       devices: [{driver: nvidia, count: 1, capabilities: [gpu]}]

  proxy:
    build:
      context: ..
      dockerfile: docker/Dockerfile
    environment:
      REGUIDE_UPSTREAM: ws://policy:8000
      REGUIDE_PORT: "8001"
    ports:
      - "8001:8001"
    depends_on:
      - policy
    restart: unless-stopped
