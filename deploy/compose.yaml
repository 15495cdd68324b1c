# The one description of a deployment of the stack.
#
#   docker compose -f deploy/compose.yaml up --build          # in containers (the default: the simulated arm)
#   impctl up                                                  # the very same file as local processes
#   impctl up --robot fri-mock                                 # through the FRI path, against the emulator
#   IMP_ROBOT=fri IMP_FRI_ADDRESS=192.170.10.2 docker compose -f deploy/compose.yaml up
#
# Everything that changes per robot or mode comes from the variables below (with their defaults);
# `impctl up` sets them from its options. Services reach the router by its name, `router`; zenoh's
# multicast scouting is off in every service (endpoints are explicit).
#
#   IMP_ROBOT       sim | fri | fri-mock: which robot config of deploy/robots/ (default sim)
#   IMP_MODE        lockstep | realtime | config (keep the robot config's mode; default)
#   IMP_LAYOUT      composed (default) | split: composed runs the gateway, controller, trajectory generator and
#                   FT estimator in one robot process (the gateway service), every key still on zenoh; split
#                   runs one process per service and needs the profile of that name as well:
#                   IMP_LAYOUT=split docker compose -f deploy/compose.yaml --profile split up  (impctl up --layout split)
#   IMP_NS, IMP_NAME    key namespace and robot name (default lab, iiwa)
#   IMP_ENDPOINT    where services find the router (default tcp/router:7447)
#   IMP_LISTEN      where the router listens (default tcp/0.0.0.0:7447)
#   IMP_BUS_MODE    zenoh mode of the services: client (default: every container has its own loopback, so
#                   peers could not reach each other directly; all traffic goes through the router) or peer
#                   (`impctl up` sets peer: local processes then talk directly over loopback)
#   IMP_PORT        the host port (on 127.0.0.1) the router's port is published on (default 7447)
#   IMP_CONFIG_DIR  the robot configs (default /app/deploy/robots in the image)
#   IMP_RECORDINGS  where recordings land (default /recordings, the volume below)
#   IMP_PARTICIPANTS    lockstep clock participants besides the controller (default trajectory)
#   IMP_FRI_ADDRESS the robot controller's address: the FRI gateway accepts datagrams from it only (default: any)
#   IMP_FRI_PORT    the FRI gateway's UDP port (default 30200)
#   IMP_FRI_BIND    the address the FRI gateway (and fri-mock) bind (default 0.0.0.0)
#   IMP_FRI_GATEWAY where fri-mock sends (default gateway, the service's name)
#   IMP_SESSION_ID  the recording's session id: a restarted recorder continues it in the next part (default: a new one)
#   IMP_SECRETS     a secrets folder (`impctl up --secure` makes one): the router then runs secured (TLS, users, access
#                   control, deploy/zenoh-router-secure.json5); each service needs IMP_CREDENTIALS (default: not secured)
#   IMP_MTLS        yes: the secured router also asks every client for a certificate (default no)
#   IMP_INSECURE    yes: let a real robot's router (IMP_ROBOT=fri) listen beyond loopback without authentication

name: impedance-stack

x-service: &service
  image: impedance-stack:${IMP_TAG:-local}
  build:
    context: ..
    dockerfile: deploy/Dockerfile
  init: true
  restart: on-failure
  environment:
    OPENBLAS_NUM_THREADS: "1"
    OMP_NUM_THREADS: "1"
    PYTHONUNBUFFERED: "1"
  stop_signal: SIGINT
  stop_grace_period: 10s

x-health: &health
  interval: 2s
  timeout: 5s
  retries: 15
  start_period: 5s

services:
  router:
    <<: *service
    restart: unless-stopped
    command: ["python", "-m", "services.router", "--listen", "${IMP_LISTEN:-tcp/0.0.0.0:7447}", "--robot", "${IMP_ROBOT:-sim}",
              "--secrets", "${IMP_SECRETS:-}", "--mtls", "${IMP_MTLS:-no}", "--insecure", "${IMP_INSECURE:-no}"]
    ports:
      - "127.0.0.1:${IMP_PORT:-7447}:7447"
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "services.health", "--listen", "${IMP_LISTEN:-tcp/0.0.0.0:7447}"]

  recorder:
    <<: *service
    command: ["python", "-m", "services.recorder", "--config", "${IMP_CONFIG_DIR:-/app/deploy/robots}/${IMP_ROBOT:-sim}.toml",
              "--endpoint", "${IMP_ENDPOINT:-tcp/router:7447}", "--ns", "${IMP_NS:-lab}", "--robot", "${IMP_NAME:-iiwa}",
              "--out", "${IMP_RECORDINGS:-/recordings}", "--bus-mode", "${IMP_BUS_MODE:-client}",
              "--session-id", "${IMP_SESSION_ID:-}", "--mode", "${IMP_MODE:-config}"]
    volumes:
      - ../recordings:/recordings
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "services.health", "--endpoint", "${IMP_ENDPOINT:-tcp/router:7447}",
             "--alive", "${IMP_NS:-lab}/${IMP_NAME:-iiwa}/@alive/recorder"]

  fri_mock:
    <<: *service
    profiles: ["fri-mock"]
    command: ["python", "-m", "services.fri_mock", "--config", "${IMP_CONFIG_DIR:-/app/deploy/robots}/${IMP_ROBOT:-sim}.toml",
              "--endpoint", "${IMP_ENDPOINT:-tcp/router:7447}", "--ns", "${IMP_NS:-lab}", "--robot", "${IMP_NAME:-iiwa}",
              "--set", "fri_mock.gateway_address=${IMP_FRI_GATEWAY:-gateway}", "--set", "fri_mock.gateway_port=${IMP_FRI_PORT:-30200}",
              "--set", "fri_mock.bind_address=${IMP_FRI_BIND:-0.0.0.0}",
              "--set", "bus.mode=${IMP_BUS_MODE:-client}"]
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "services.health", "--endpoint", "${IMP_ENDPOINT:-tcp/router:7447}",
             "--alive", "${IMP_NS:-lab}/${IMP_NAME:-iiwa}/@alive/fri_mock"]

  gateway:
    <<: *service
    command: ["python", "-m", "services.gateway", "--config", "${IMP_CONFIG_DIR:-/app/deploy/robots}/${IMP_ROBOT:-sim}.toml",
              "--endpoint", "${IMP_ENDPOINT:-tcp/router:7447}", "--ns", "${IMP_NS:-lab}", "--robot", "${IMP_NAME:-iiwa}",
              "--mode", "${IMP_MODE:-config}", "--lockstep-participants", "${IMP_PARTICIPANTS:-trajectory}",
              "--layout", "${IMP_LAYOUT:-composed}",
              "--set", "fri.port=${IMP_FRI_PORT:-30200}", "--set", "fri.bind_address=${IMP_FRI_BIND:-0.0.0.0}",
              "--set", "fri.controller_address=${IMP_FRI_ADDRESS:-}",
              "--set", "bus.mode=${IMP_BUS_MODE:-client}"]
    # The FRI backend answers the robot controller on UDP 30200 (host network for a real robot).
    ports:
      - "30200:30200/udp"
    depends_on:
      router:
        condition: service_healthy
      recorder:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "services.health", "--endpoint", "${IMP_ENDPOINT:-tcp/router:7447}",
             "--alive", "${IMP_NS:-lab}/${IMP_NAME:-iiwa}/@alive/gateway"]

  controller:
    <<: *service
    profiles: ["split"]  # in the composed layout the gateway service runs it
    command: ["python", "-m", "services.controller", "--config", "${IMP_CONFIG_DIR:-/app/deploy/robots}/${IMP_ROBOT:-sim}.toml",
              "--endpoint", "${IMP_ENDPOINT:-tcp/router:7447}", "--ns", "${IMP_NS:-lab}", "--robot", "${IMP_NAME:-iiwa}",
              "--mode", "${IMP_MODE:-config}",
              "--set", "bus.mode=${IMP_BUS_MODE:-client}"]
    depends_on:
      gateway:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "services.health", "--endpoint", "${IMP_ENDPOINT:-tcp/router:7447}",
             "--alive", "${IMP_NS:-lab}/${IMP_NAME:-iiwa}/@alive/controller"]

  trajectory:
    <<: *service
    profiles: ["split"]  # in the composed layout the gateway service runs it
    command: ["python", "-m", "services.trajectory", "--config", "${IMP_CONFIG_DIR:-/app/deploy/robots}/${IMP_ROBOT:-sim}.toml",
              "--endpoint", "${IMP_ENDPOINT:-tcp/router:7447}", "--ns", "${IMP_NS:-lab}", "--robot", "${IMP_NAME:-iiwa}",
              "--mode", "${IMP_MODE:-config}", "--lockstep-participants", "${IMP_PARTICIPANTS:-trajectory}",
              "--set", "bus.mode=${IMP_BUS_MODE:-client}"]
    depends_on:
      controller:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "services.health", "--endpoint", "${IMP_ENDPOINT:-tcp/router:7447}",
             "--alive", "${IMP_NS:-lab}/${IMP_NAME:-iiwa}/@alive/trajectory"]

  ft_estimator:
    <<: *service
    profiles: ["split"]  # in the composed layout the gateway service runs it
    command: ["python", "-m", "services.ft_estimator", "--config", "${IMP_CONFIG_DIR:-/app/deploy/robots}/${IMP_ROBOT:-sim}.toml",
              "--endpoint", "${IMP_ENDPOINT:-tcp/router:7447}", "--ns", "${IMP_NS:-lab}", "--robot", "${IMP_NAME:-iiwa}",
              "--mode", "${IMP_MODE:-config}",
              "--set", "bus.mode=${IMP_BUS_MODE:-client}"]
    depends_on:
      gateway:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "services.health", "--endpoint", "${IMP_ENDPOINT:-tcp/router:7447}",
             "--alive", "${IMP_NS:-lab}/${IMP_NAME:-iiwa}/@alive/ft_estimator"]

  # The live view: every key, the arm's frames and geometry, the controller's config as parameters, on a
  # Foxglove WebSocket (open ws://127.0.0.1:8765 in Foxglove; the layout is deploy/foxglove-layout.json).
  # In a container it binds every interface and is published on the host's loopback only. Its WebSocket has no
  # authentication: secured, it runs as the user foxglove (IMP_CREDENTIALS), and impctl up --secure keeps it on loopback.
  #   IMP_FOXGLOVE_HOST, IMP_FOXGLOVE_PORT   where it listens (default 0.0.0.0:8765; impctl up: 127.0.0.1)
  foxglove:
    <<: *service
    command: ["python", "-m", "services.foxglove", "--config", "${IMP_CONFIG_DIR:-/app/deploy/robots}/${IMP_ROBOT:-sim}.toml",
              "--endpoint", "${IMP_ENDPOINT:-tcp/router:7447}", "--ns", "${IMP_NS:-lab}", "--robot", "${IMP_NAME:-iiwa}",
              "--host", "${IMP_FOXGLOVE_HOST:-0.0.0.0}", "--port", "${IMP_FOXGLOVE_PORT:-8765}",
              "--set", "bus.mode=${IMP_BUS_MODE:-client}"]
    ports:
      - "127.0.0.1:${IMP_FOXGLOVE_PORT:-8765}:${IMP_FOXGLOVE_PORT:-8765}"
    depends_on:
      router:
        condition: service_healthy
    healthcheck:
      <<: *health
      test: ["CMD", "python", "-m", "services.health", "--endpoint", "${IMP_ENDPOINT:-tcp/router:7447}",
             "--alive", "${IMP_NS:-lab}/${IMP_NAME:-iiwa}/@alive/foxglove"]
