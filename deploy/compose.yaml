# A class of any size: identical tissue replicas behind nginx with sticky routing.
#
#   export TISSUE_TOKEN=$(python3 -c 'import secrets; print(secrets.token_urlsafe(24))')
#   docker compose -f deploy/compose.yaml up --build
#   open http://localhost:8088/?token=$TISSUE_TOKEN   (every tab its own tissue; REST: /api/...)
#
# Served under another name than localhost:8088 or 127.0.0.1:8088 (both answered), set
# TISSUE_PUBLIC_HOST to the name:port the browsers use (each replica refuses other Host
# names: DNS rebinding).
#
# Each replica runs `tissue serve --mode private` (a tissue per browser tab) and holds its
# sessions in memory only (nothing on disk is shared), so replicas are interchangeable; the
# proxy keeps one browser on one replica (deploy/nginx/tissue.conf). Size: docs/classroom.md
# (sessions per replica at >= 30 updates/s; a class of 200 is ~200 / that number replicas).
# To add a replica: copy a replica-N service and add it to the upstream of tissue.conf.

x-replica: &replica
  build:
    context: ..
    dockerfile: Dockerfile
  image: tissue:latest
  command: ["tissue", "serve", "--host", "0.0.0.0", "--headless", "--port", "8080",
            "--allow-host", "${TISSUE_PUBLIC_HOST:-localhost:8088}",
            "--allow-host", "localhost:8088", "--allow-host", "127.0.0.1:8088",
            "--mode", "private", "--workers", "2", "--max-sessions", "5", "--idle-minutes", "10",
            # the proxy's X-Forwarded-For names each student (per-client bounds); only the
            # proxy reaches the replicas (no published port), so its network is trusted
            "--trusted-proxy", "10.0.0.0/8", "--trusted-proxy", "172.16.0.0/12",
            "--trusted-proxy", "192.168.0.0/16"]
  environment:
    # Required by a non-loopback bind; every request but /api/health and /api/ready needs it.
    TISSUE_TOKEN: ${TISSUE_TOKEN:?set TISSUE_TOKEN (see the top of this file)}
  expose: ["8080"]
  restart: unless-stopped
  healthcheck:
    test: ["CMD", "python3", "-c",
           "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8080/api/health', timeout=3)"]
    interval: 10s
    timeout: 5s
    retries: 3
    start_period: 30s

services:
  replica-1: *replica
  replica-2: *replica
  replica-3: *replica

  proxy:
    image: nginx:1.27-alpine
    ports: ["8088:80"]
    volumes:
      - ./nginx/tissue.conf:/etc/nginx/conf.d/default.conf:ro
    depends_on: [replica-1, replica-2, replica-3]
    restart: unless-stopped
