# flexinv trajectory service: `docker build -t flexinv .` then
#   docker run -e FLEXINV_HTTP_TOKEN=$(openssl rand -hex 32) -p 7447:7447 -p 8080:8080 flexinv
# Inside a container the service must listen on 0.0.0.0 to be reachable through -p, and
# `flexinv serve` refuses HTTP off loopback without a bearer token (FLEXINV_HTTP_TOKEN, or
# --http-token-file on a mounted secret), as the postgres image requires its password.
# Zenoh on 0.0.0.0 is open to the network, which `flexinv serve` refuses without
# authentication unless told --zenoh-insecure, as this default does: for anything but a
# trusted network, mount a configuration with authentication, access control and TLS
# (config/README.md) and pass --zenoh-config instead.
FROM python:3.11-slim

# gcc: the solvers compile their CasADi functions once into a disk cache (FLEXINV_COMPILE=0
# runs them interpreted without it); curl: the HEALTHCHECK.
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev curl \
    && rm -rf /var/lib/apt/lists/*

RUN useradd --create-home --uid 10001 flexinv
WORKDIR /app

# The install is the Makefile's (target .venv): the pinned lock file, then the package
# without dependencies, in editable mode, from the project's own files.
COPY pyproject.toml requirements-lock.txt README.md ./
COPY flexinv/ flexinv/
COPY schemas/ schemas/
COPY solvers/ solvers/
COPY service/ service/
COPY client/ client/
COPY plant_sim/ plant_sim/
RUN python -m pip install --quiet --upgrade pip \
    && python -m pip install --quiet -r requirements-lock.txt \
    && python -m pip install --quiet --no-deps -e '.[dev]'

COPY config/ config/
USER flexinv
ENV PYTHONDONTWRITEBYTECODE=1 \
    FLEXINV_CACHE_DIR=/home/flexinv/.cache/flexinv
RUN mkdir -p /home/flexinv/.cache/flexinv

EXPOSE 7447 8080
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD curl -fsS --max-time 4 http://127.0.0.1:8080/healthz || exit 1

ENTRYPOINT ["flexinv", "serve"]
CMD ["--zenoh-listen", "tcp/0.0.0.0:7447", "--zenoh-insecure", "--http", "0.0.0.0:8080", \
     "--store", "/home/flexinv/.cache/flexinv/results.sqlite3"]
