# One image for every semmap service; the command picks the service:
#   docker build -f deploy/Dockerfile -t semmap .
#   docker run --rm semmap run analyzer --connect tcp/ROUTER:7447
# (docker-compose.yml builds it and runs one container per service.)
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    NUMBA_CACHE_DIR=/var/cache/semmap/numba \
    SEMMAP_CACHE_DIR=/var/cache/semmap/model

# the services run as an unprivileged user; /out and /data are where compose mounts its volumes
# (a new named volume takes the owner of the folder it is mounted on); SEMMAP_CACHE_DIR holds the
# detector's build products (its default, beside the installed package, is root's)
RUN groupadd --system --gid 10001 semmap \
    && useradd --system --uid 10001 --gid semmap --create-home --home-dir /home/semmap --shell /usr/sbin/nologin semmap \
    && mkdir -p /out /data /var/cache/semmap/numba /var/cache/semmap/model \
    && chown semmap:semmap /out /data /var/cache/semmap /var/cache/semmap/numba /var/cache/semmap/model

WORKDIR /src
COPY pyproject.toml README.md ./
COPY deploy/constraints.txt deploy/constraints.txt
COPY common common
COPY services services
# torch from PyTorch's CPU index (the CPU build, not the multi-GB CUDA one from PyPI)
RUN pip install --extra-index-url https://download.pytorch.org/whl/cpu -c deploy/constraints.txt . \
    && rm -rf /src/build

# the Zenoh session files the compose services use (SEMMAP_ZENOH_CONFIG=/etc/semmap/zenoh/client.json5)
COPY deploy/zenoh /etc/semmap/zenoh

USER 10001:10001
WORKDIR /home/semmap
ENTRYPOINT ["semmap"]
CMD ["--help"]
