# flexinv, the runtime image, in two roles (docs/deployment.md):
#   docker build -t flexinv .
#   docker run -e FLEXINV_HTTP_TOKEN=$(openssl rand -hex 32) -p 7447:7447 -p 8080:8080 flexinv
#   docker run -p 7447:7447 flexinv router
#   docker run -e FLEXINV_HTTP_TOKEN=... flexinv replica --zenoh-mode client \
#       --zenoh-connect tcp/ROUTER:7447
# Inside a container the service must listen on 0.0.0.0 to be reachable through -p, and
# `flexinv serve` refuses HTTP off loopback without a bearer token (FLEXINV_HTTP_TOKEN, or
# --http-token-file on a mounted secret). Zenoh on 0.0.0.0 is open to the network, which
# flexinv refuses without authentication unless told --zenoh-insecure, as this default
# does: for anything but a trusted network, mount a configuration with authentication,
# access control and TLS (config/README.md) and pass --zenoh-config.
# With podman, build with --format docker (the OCI format drops the HEALTHCHECK).

# ---------------------------------------------------------------- build stage
FROM python:3.11-slim AS build

# gcc: the solvers' per-sample CasADi functions are compiled here, once, into the cache
# that the runtime stage ships; the runtime stage has no compiler.
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*

ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PYTHONDONTWRITEBYTECODE=1 \
    FLEXINV_CACHE_DIR=/opt/flexinv/cache
RUN python3 -m venv /opt/flexinv \
    && /opt/flexinv/bin/python -m pip install --quiet pip==25.0.1
# the runtime lock only (no test, lint, fuzz or plot tools), then the package itself,
# not editable, without dependencies
COPY requirements-runtime.txt /src/
RUN /opt/flexinv/bin/python -m pip install --quiet -r /src/requirements-runtime.txt
COPY pyproject.toml README.md /src/
COPY flexinv/ /src/flexinv/
COPY schemas/ /src/schemas/
COPY solvers/ /src/solvers/
COPY service/ /src/service/
COPY client/ /src/client/
COPY plant_sim/ /src/plant_sim/
RUN /opt/flexinv/bin/python -m pip install --quiet --no-deps /src \
    && rm -rf /src/build
COPY docker/ /opt/flexinv/docker/
RUN /opt/flexinv/bin/python /opt/flexinv/docker/precompile.py \
    && find /opt/flexinv -name __pycache__ -prune -exec rm -rf {} +

# ---------------------------------------------------------------- runtime stage
FROM python:3.11-slim

RUN useradd --create-home --uid 10001 flexinv \
    && mkdir -p /var/lib/flexinv && chown flexinv /var/lib/flexinv
COPY --from=build /opt/flexinv /opt/flexinv
COPY config/ /opt/flexinv/config/

USER flexinv
WORKDIR /home/flexinv
# the ports are set here once: the entrypoint listens on them, the HEALTHCHECK asks them
ENV PATH=/opt/flexinv/bin:$PATH \
    PYTHONDONTWRITEBYTECODE=1 \
    FLEXINV_CACHE_DIR=/opt/flexinv/cache \
    FLEXINV_BIND=0.0.0.0 \
    FLEXINV_ZENOH_PORT=7447 \
    FLEXINV_HTTP_PORT=8080 \
    FLEXINV_STORE=/var/lib/flexinv/results.sqlite3

EXPOSE 7447 8080
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["/opt/flexinv/bin/python", "/opt/flexinv/docker/healthcheck.py"]

ENTRYPOINT ["/opt/flexinv/docker/entrypoint.sh"]
CMD ["replica"]
