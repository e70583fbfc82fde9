# The ReGuide proxy. Build from the repository root:
#   docker build -f docker/Dockerfile -t reguide-proxy .
FROM python:3.11-slim

WORKDIR /app
COPY pyproject.toml README.md ./
COPY proxy ./proxy
COPY stats ./stats
COPY sim_clients ./sim_clients
COPY robot_client ./robot_client
RUN pip install --no-cache-dir .

# Environment knobs read by the entrypoint below; override them in compose or `docker run -e`.
ENV REGUIDE_UPSTREAM=ws://policy:8000 \
    REGUIDE_PORT=8001 \
    REGUIDE_UPSTREAM_TIMEOUT=30

EXPOSE 8001
HEALTHCHECK --interval=10s --timeout=3s --start-period=5s --retries=3 \
  CMD python -c "import os, urllib.request; urllib.request.urlopen(f'http://127.0.0.1:{os.environ[\"REGUIDE_PORT\"]}/healthz', timeout=2)"

ENTRYPOINT ["sh", "-c", "exec reguide-proxy serve --host 0.0.0.0 --port \"$REGUIDE_PORT\" --upstream \"$REGUIDE_UPSTREAM\" --upstream-timeout \"$REGUIDE_UPSTREAM_TIMEOUT\" \"$@\"", "--"]
