# A zenoh router, the inference service and the simulated arm client.
#   docker compose -f docker/compose.yaml up --build
# The service and the arm both connect to the router; scale the service with
#   docker compose -f docker/compose.yaml up --scale serve=3
# (see README: several replicas behind zenoh routers).
services:
  zenoh:
    image: eclipse/zenoh:1.10.2
    restart: unless-stopped
    command: ["--no-multicast-scouting", "-l", "tcp/0.0.0.0:7447"]
    ports:
      - "7447:7447"

  serve:
    build:
      context: ..
      dockerfile: docker/serve-cpu.Dockerfile
    restart: unless-stopped
    environment:
      NR3D_ZENOH_MODE: client
      NR3D_ZENOH_CONNECT: tcp/zenoh:7447
      NR3D_ZENOH_LISTEN: ""
      # NR3D_MODEL: /models/policy.onnx   # unset: the bundled default policy
      # NR3D_API_TOKEN: change-me
    # volumes:
    #   - ./models:/models:ro
    ports:
      - "8000:8000"
    depends_on:
      - zenoh

  arm:
    build:
      context: ..
      dockerfile: docker/sim.Dockerfile
    command: ["eval", "--task", "touch_cube", "--episodes", "10", "--zenoh", "tcp/zenoh:7447"]
    depends_on:
      - zenoh
      - serve
