# Open the lab's Redis to worker machines on the lab network, with a password (README, "Deploy"):
#
#   LIGHTDOME_REDIS_PASSWORD=… docker compose -f docker-compose.yml -f deploy/compose.lab-network.yml \
#       --profile sim up -d
#
# A worker machine then joins with one command (its stores on S3, or the data folder at the same path):
#
#   lightdome worker --redis redis://:PASSWORD@LAB-HOST:6379/0 --s3-endpoint http://S3-HOST:9000
#
# Redis answers on every address of the lab host (LIGHTDOME_REDIS_BIND narrows it, e.g. to the lab
# network's address); every service of this file reaches it with the same password.
x-redis-url: &redis-url
  LIGHTDOME_REDIS_URL: redis://:${LIGHTDOME_REDIS_PASSWORD:?set LIGHTDOME_REDIS_PASSWORD}@redis:6379/0

services:
  redis:
    command: ["redis-server", "--appendonly", "yes",
              "--requirepass", "${LIGHTDOME_REDIS_PASSWORD:?set LIGHTDOME_REDIS_PASSWORD}"]
    ports: ["${LIGHTDOME_REDIS_BIND:-0.0.0.0}:6379:6379"]
    environment:
      REDISCLI_AUTH: ${LIGHTDOME_REDIS_PASSWORD:?set LIGHTDOME_REDIS_PASSWORD}  # for the health check's redis-cli
  rig:
    environment: *redis-url
  rig-hardware:
    environment: *redis-url
  jobs:
    environment: *redis-url
  worker:
    environment: *redis-url
  render:
    environment: *redis-url
  web:
    environment: *redis-url
