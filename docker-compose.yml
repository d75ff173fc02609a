# lightdome lab install: one image (deploy/Dockerfile) for every service.
#
#   cp deploy/lightdome.env.example deploy/lightdome.env    # set LIGHTDOME_TOKEN
#   docker compose --profile sim up -d --build              # simulated dome
#   docker compose --profile hardware up -d --build         # the real rig on /dev/ttyDXL (deploy/99-*.rules)
#   docker compose --profile sim up -d --scale worker=4     # more workers
#   open http://127.0.0.1:8080/
#
# Only `web` publishes a port, on 127.0.0.1; the services talk on the compose network.
# The commands are the ones the command-line table (services/lightdome/stack/commands.py) builds, which
# `lightdome up`, `lightdome capture` and the tests run; tests/system/test_compose.py checks each one.

x-lightdome: &lightdome
  image: lightdome:latest
  build:
    context: .
    dockerfile: deploy/Dockerfile
  env_file: deploy/lightdome.env
  environment: &env
    LIGHTDOME_REDIS_URL: redis://redis:6379/0
    # the names the services reach each other by (every service's Guard answers only its Host names)
    LIGHTDOME_ALLOWED_HOSTS: rig,jobs,render,web
  restart: unless-stopped
  init: true
  stop_grace_period: 20s

services:
  redis:
    image: redis:7-alpine
    command: ["redis-server", "--appendonly", "yes"]
    volumes: ["redis-data:/data"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
    restart: unless-stopped

  # Simulated dome and rig service in one container: the servo emulator's pty must be opened by the
  # rig in the same container. `lightdome up --only dome,rig` supervises the two.
  rig:
    <<: *lightdome
    profiles: ["sim"]
    command: ["up", "--only", "dome,rig", "--data-dir", "/data", "--host", "0.0.0.0", "--port", "8000",
              "--scene", "${LIGHTDOME_SCENE:-can}", "--time-scale", "1"]
    volumes: ["captures:/data/captures"]
    healthcheck: &health-rig
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8001/healthz', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 12
      start_period: 30s

  # The real rig: the U2D2 passed through under its udev name.
  rig-hardware:
    <<: *lightdome
    profiles: ["hardware"]
    command: ["rig", "--config", "/etc/lightdome/rig.yaml", "--data-dir", "/data/captures",
              "--host", "0.0.0.0", "--port", "8001"]
    devices: ["/dev/ttyDXL:/dev/ttyDXL"]
    group_add: ["dialout"]
    volumes:
      - captures:/data/captures
      - ./deploy/rig-hardware.yaml:/etc/lightdome/rig.yaml:ro
    networks:
      default:
        aliases: ["rig"]
    healthcheck: *health-rig

  jobs:
    <<: *lightdome
    command: ["jobs-api", "--host", "0.0.0.0", "--port", "8030", "--data-root", "/data",
              "--objects-dir", "/data/objects", "--captures-dir", "/data/captures"]
    depends_on:
      redis: {condition: service_healthy}
    volumes: ["captures:/data/captures:ro", "objects:/data/objects"]
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8030/healthz', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 12
      start_period: 20s

  worker:
    <<: *lightdome
    command: ["worker", "--concurrency", "1"]
    depends_on:
      redis: {condition: service_healthy}
    volumes: ["captures:/data/captures:ro", "objects:/data/objects"]
    healthcheck:
      test: ["CMD", "pgrep", "-f", "lightdome worker"]
      interval: 15s
      timeout: 5s
      retries: 3

  render:
    <<: *lightdome
    command: ["render", "--serve", "--stores", "/data/objects", "--host", "0.0.0.0", "--port", "8003"]
    volumes: ["objects:/data/objects:ro"]
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8003/healthz', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 12
      start_period: 20s

  web:
    <<: *lightdome
    command: ["web", "--host", "0.0.0.0", "--port", "8080",
              "--rig-url", "http://rig:8001", "--jobs-url", "http://jobs:8030",
              "--render-url", "http://render:8003",
              "--captures-dir", "/data/captures", "--objects-dir", "/data/objects",
              "--scene", "${LIGHTDOME_SCENE:-can}", "--dome-url", "http://rig:8004"]
    ports: ["127.0.0.1:8080:8080"]
    depends_on:
      jobs: {condition: service_healthy}
      render: {condition: service_healthy}
    volumes: ["captures:/data/captures:ro", "objects:/data/objects"]
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/healthz', timeout=3)"]
      interval: 10s
      timeout: 5s
      retries: 12
      start_period: 10s

volumes:
  captures:
  objects:
  redis-data:
