# Brass: the API or a render worker (the same image; compose.yaml runs both).
# Its steps are the README's install; CI builds and runs it (scripts/check-container).
FROM debian:bookworm-slim

# System packages: Python, and Debian's PoCL (the OpenCL CPU device, with its clang).
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv pocl-opencl-icd ocl-icd-libopencl1 ca-certificates \
 && rm -rf /var/lib/apt/lists/*

RUN python3 -m venv /opt/brass
ENV PATH=/opt/brass/bin:$PATH

WORKDIR /src
COPY . /src
# Optional, for a build without PyPI (an air-gapped farm, or CI): pip reads these as
# PIP_NO_INDEX / PIP_FIND_LINKS, e.g. --build-arg PIP_NO_INDEX=1
# --build-arg PIP_FIND_LINKS=http://127.0.0.1:8765/ (a wheelhouse made with
# `pip wheel '.[postgres]' 'setuptools>=68' -w DIR`, served over the host network).
ARG PIP_NO_INDEX
ARG PIP_FIND_LINKS
RUN pip install --no-cache-dir '.[postgres]'

# Caches only (kernel builds, converted images): the job store and the images are
# in PostgreSQL. One volume per container or shared, either works.
ENV POCL_CACHE_DIR=/cache/pocl \
    BRASS_DATA_DIR=/cache/data
RUN useradd --system --uid 10001 --home-dir /cache brass \
 && mkdir -p /cache/pocl /cache/data \
 && chown -R brass: /cache
VOLUME /cache
USER brass
WORKDIR /cache

EXPOSE 8000
# Beyond loopback the API refuses to start without a token: set BRASS_TOKEN.
# BRASS_DATABASE_URL=postgresql+psycopg://... points it (and the workers) at the job store.
CMD ["brass", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "0"]
