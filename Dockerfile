# The Social Planner service: `ccc serve` (JSON logs, migrations to head at start).
#   docker build -t social-planner .
#   docker run -p 8000:8000 -e CCC_OPERATOR_TOKEN=... -e CCC_AUDITOR_TOKEN=... \
#              -e DATABASE_URL=postgresql+psycopg://sp:...@db/sp social-planner
# or, with PostgreSQL beside it: `docker compose up` (compose.yaml, .env.example).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1
WORKDIR /srv
COPY pyproject.toml README.md ./
COPY planner planner
COPY sim sim
COPY db db
COPY ledger ledger
COPY registry registry
COPY wire wire
COPY app app
COPY sim_client sim_client
COPY migrations migrations
RUN pip install . \
    && useradd --create-home --uid 10001 planner \
    && mkdir /data && chown planner /data

USER planner
WORKDIR /home/planner
ENV CCC_ENVIRONMENT=production \
    DATABASE_URL=sqlite:////data/social-planner.sqlite3
EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --retries=3 \
    CMD python -c "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status != 200)"
CMD ["ccc", "serve", "--host", "0.0.0.0", "--port", "8000"]
