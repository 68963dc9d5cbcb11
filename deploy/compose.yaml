# andon on one host: Redis (the shared lighting state), two engine nodes and an nginx
# reverse proxy that keeps each viewer on one node. See docs/deploy.md, "docker compose".
#
#   cp deploy/andon.env.example deploy/andon.env    # then set both tokens in it
#   docker compose -f deploy/compose.yaml --profile gpu up -d --build   # NVIDIA GPU host
#   docker compose -f deploy/compose.yaml --profile cpu up -d --build   # CPU-only (Mesa)
#
# Headsets and the operator page connect to http://HOST:8080/ (ANDON_HTTP_PORT).
# On a GPU host the two nodes take GPUs ANDON_GPU_1 and ANDON_GPU_2 (default 0 and 1; set
# both to 0 on a one-GPU machine). All nodes share Redis (ANDON_STORE) and one data
# volume; the shared store arrives with the Redis store.

name: andon

x-engine: &engine
  env_file: andon.env
  environment: &engine-env
    ANDON_HOST: 0.0.0.0
    ANDON_PORT: "8000"
    ANDON_DATA_DIR: /var/lib/andon
    ANDON_STORE: redis://redis:6379/0
    # only the proxy reaches the nodes (the backend network is internal): let uvicorn take
    # the client address from its X-Forwarded-For
    FORWARDED_ALLOW_IPS: "*"
  restart: unless-stopped
  depends_on:
    redis:
      condition: service_healthy
  read_only: true
  tmpfs:
    - /tmp
    - /var/cache/andon:uid=10001,gid=10001
  cap_drop:
    - ALL
  security_opt:
    - no-new-privileges:true
  stop_grace_period: 30s
  expose:
    - "8000"

x-gpu-engine: &gpu-engine
  <<: *engine
  image: andon:gpu
  build:
    context: ..
    dockerfile: deploy/Dockerfile.gpu
  profiles: [gpu]
  environment:
    <<: *engine-env
    ANDON_RENDERER: gl

x-cpu-engine: &cpu-engine
  <<: *engine
  image: andon:cpu
  build:
    context: ..
    dockerfile: deploy/Dockerfile.cpu
  profiles: [cpu]

services:
  redis:
    image: redis:7.2-bookworm
    command: ["redis-server", "/usr/local/etc/redis/redis.conf"]
    volumes:
      - ./redis.conf:/usr/local/etc/redis/redis.conf:ro
      - redis-data:/data
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10
      start_period: 10s
    restart: unless-stopped
    stop_grace_period: 30s
    networks:
      - backend

  engine-1:
    <<: *gpu-engine
    volumes:
      - andon-data:/var/lib/andon
    networks:
      - backend
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              device_ids: ["${ANDON_GPU_1:-0}"]
              capabilities: [gpu]

  engine-2:
    <<: *gpu-engine
    volumes:
      - andon-data:/var/lib/andon
    networks:
      - backend
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              device_ids: ["${ANDON_GPU_2:-1}"]
              capabilities: [gpu]

  engine-1-cpu:
    <<: *cpu-engine
    volumes:
      - andon-data:/var/lib/andon
    networks:
      backend:
        aliases: [engine-1]

  engine-2-cpu:
    <<: *cpu-engine
    volumes:
      - andon-data:/var/lib/andon
    networks:
      backend:
        aliases: [engine-2]

  proxy:
    image: nginx:1.28-bookworm
    volumes:
      - ./nginx.conf:/etc/nginx/nginx.conf:ro
    ports:
      - "${ANDON_HTTP_PORT:-8080}:80"
    depends_on:
      engine-1:
        condition: service_healthy
        required: false
      engine-2:
        condition: service_healthy
        required: false
      engine-1-cpu:
        condition: service_healthy
        required: false
      engine-2-cpu:
        condition: service_healthy
        required: false
    restart: unless-stopped
    networks:
      - frontend
      - backend

networks:
  frontend: {}
  backend:
    internal: true

volumes:
  redis-data: {}
  # the data directory every node shares: scene bundles (their records live in Redis) and
  # the folders uploads are staged in; one file system, so a scene is swapped in by renames
  andon-data: {}
