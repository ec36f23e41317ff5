# PostgreSQL and the Social Planner service, for integrators:
#   cp .env.example .env   # then set the three secrets in it
#   docker compose up --build
# The service listens on 127.0.0.1:8000 (/docs, /readyz, /metrics); it migrates the
# database to the newest schema when it starts. One SP worker per container: to scale
# out, run more `sp` replicas on the same database (docs/service.md).
services:
  db:
    image: postgres:15
    environment:
      POSTGRES_USER: sp
      POSTGRES_DB: sp
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}
    volumes:
      - pgdata:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U sp -d sp"]
      interval: 5s
      timeout: 3s
      retries: 20
  sp:
    build: .
    depends_on:
      db:
        condition: service_healthy
    environment:
      CCC_ENVIRONMENT: production
      DATABASE_URL: postgresql+psycopg://sp:${POSTGRES_PASSWORD:?set POSTGRES_PASSWORD in .env}@db:5432/sp
      CCC_OPERATOR_TOKEN: ${CCC_OPERATOR_TOKEN:?set CCC_OPERATOR_TOKEN in .env}
      CCC_AUDITOR_TOKEN: ${CCC_AUDITOR_TOKEN:?set CCC_AUDITOR_TOKEN in .env}
    ports:
      - "127.0.0.1:8000:8000"
    restart: unless-stopped
volumes:
  pgdata:
