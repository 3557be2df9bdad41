# A server on PostgreSQL and two simulated robots:  docker compose -f docker/compose.yaml up
# Needs APETUNE_API_TOKEN in the environment (mutating REST calls send it as a Bearer token).
# The REST API is then on http://127.0.0.1:8000 (create a campaign there or with curl).
name: apetune

x-agent: &agent
  build: { context: .., dockerfile: docker/Dockerfile }
  image: apetune:latest
  depends_on: [server]
  restart: unless-stopped

services:
  postgres:
    image: postgres:16
    environment:
      POSTGRES_USER: apetune
      POSTGRES_PASSWORD: apetune
      POSTGRES_DB: apetune
    volumes: [pgdata:/var/lib/postgresql/data]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U apetune -d apetune"]
      interval: 2s
      retries: 30

  server:
    image: apetune:latest
    build: { context: .., dockerfile: docker/Dockerfile }
    depends_on:
      postgres: { condition: service_healthy }
    environment:
      APETUNE_DATABASE_URL: postgresql+psycopg://apetune:apetune@postgres:5432/apetune
      # Binding 0.0.0.0 inside the container: protect the mutating REST calls with a token.
      APETUNE_API_TOKEN: ${APETUNE_API_TOKEN:?set APETUNE_API_TOKEN to a secret, e.g. from openssl rand -hex 32}
      APETUNE_LEASE_SECONDS: "60"
    command: >-
      server --http 0.0.0.0:8000 --zenoh tcp/0.0.0.0:7447
    ports:
      - "127.0.0.1:8000:8000"
      - "127.0.0.1:7447:7447"
    restart: unless-stopped

  # Containers talk over the compose network; agents reach the server by its service name.
  agent-1:
    <<: *agent
    command: >-
      agent --robot sim --model DNRC --name sim-1 --connect tcp/server:7447

  agent-2:
    <<: *agent
    command: >-
      agent --robot sim --model DNRC --name sim-2 --connect tcp/server:7447

volumes:
  pgdata:
