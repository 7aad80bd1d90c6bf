# dfd image: one image for both roles.
#   docker build -t dfd:0.1.0 .
#   docker run --rm --shm-size=1g dfd:0.1.0 dfd-learner serve --local-workers 2
#   docker run --rm --shm-size=1g dfd:0.1.0 dfd-worker --connect tcp/LEARNER_HOST:7447
# Options come as flags or as DFD_* environment variables (deploy/README.md).
# The shared noise table (256 MiB) is created under /dev/shm, whose Docker default is 64 MiB:
# always run with --shm-size (docker-compose.yml sets shm_size).

ARG PYTHON_IMAGE=python:3.11.14-slim-bookworm

FROM ${PYTHON_IMAGE} AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY protocol/ protocol/
COPY learner/ learner/
COPY worker/ worker/
COPY lab/ lab/
RUN pip wheel --no-cache-dir --no-deps --wheel-dir /wheels .

FROM ${PYTHON_IMAGE}
# tini is PID 1: it forwards the stop signal to the dfd process and reaps the worker's spawned
# rollout processes. MuJoCo needs no GL libraries as long as nothing renders, so none are installed.
RUN apt-get update \
    && apt-get install -y --no-install-recommends tini \
    && rm -rf /var/lib/apt/lists/*
COPY --from=build /wheels /wheels
RUN pip install --no-cache-dir /wheels/*.whl && rm -rf /wheels

# Zenoh configs (router, TLS, ACL) so that DFD_ZENOH_CONFIG=/etc/dfd/zenoh/<file> works as is.
COPY deploy/zenoh/ /etc/dfd/zenoh/

RUN groupadd --gid 10001 dfd \
    && useradd --uid 10001 --gid 10001 --create-home --shell /usr/sbin/nologin dfd \
    && mkdir -p /var/lib/dfd \
    && chown dfd:dfd /var/lib/dfd
# A named volume mounted on /var/lib/dfd starts out with this directory's owner, so run
# directories under it are writable by the unprivileged user.
WORKDIR /var/lib/dfd

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    DFD_LISTEN=tcp/0.0.0.0:7447

# Numeric so that Kubernetes can check runAsNonRoot against the image.
USER 10001:10001
EXPOSE 7447/tcp
# SIGINT raises KeyboardInterrupt, so Python unwinds and closes its Zenoh sessions; the default
# action of SIGTERM would end the process on the spot.
STOPSIGNAL SIGINT
ENTRYPOINT ["/usr/bin/tini", "--"]
CMD ["dfd-worker"]
