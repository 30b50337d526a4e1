# One image for every pacekeeper service (router, ground station, obstacle, vehicles, agents).
#   With a registry:    docker build -t pacekeeper:latest .
#   Without one:        docker/build-image.sh   (a Debian base built by debootstrap, wheels from the host)
ARG BASE_IMAGE=python:3.11-slim
FROM ${BASE_IMAGE}
ENV PYTHONUNBUFFERED=1 PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_NO_CACHE_DIR=1 MPLBACKEND=Agg \
    PATH=/opt/venv/bin:$PATH
# wheelhouse/ holds the dependencies' wheels when prepared (docker/build-wheelhouse.sh): then the
# build needs no network at all; when it is empty, pip fetches from the package index as usual.
COPY wheelhouse/ /wheelhouse/
COPY pyproject.toml README.md /src/
COPY coordination /src/coordination
COPY fleetlink /src/fleetlink
COPY mavlinkio /src/mavlinkio
COPY records /src/records
COPY agent /src/agent
COPY ground_station /src/ground_station
COPY sim /src/sim
COPY world /src/world
COPY pacekeeper /src/pacekeeper
COPY configs /src/configs
RUN python3 -m venv /opt/venv \
    && if ls /wheelhouse/*.whl >/dev/null 2>&1; then \
         pip install --no-index --find-links=/wheelhouse /src; \
       else \
         pip install /src; \
       fi \
    && rm -rf /wheelhouse /src/build \
    && pacekeeper --help >/dev/null
WORKDIR /data
CMD ["pacekeeper", "--help"]
