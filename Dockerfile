# syntax=docker/dockerfile:1
# WorldDrive service image: `worlddrive serve` on port 8000, healthy once GET /readyz answers 200.
#
#   docker build -t worlddrive:cpu .                                  # CPU (default)
#   docker build -t worlddrive:cuda --build-arg VARIANT=cuda .        # CUDA (needs the NVIDIA runtime)
#   docker run --rm -p 8000:8000 worlddrive:cpu
#   docker run --rm --gpus all -p 8000:8000 worlddrive:cuda
#
# The variant sets WORLDDRIVE_DEVICE (cpu or cuda): the CUDA image plans and simulates on the GPU and
# stops at start-up, naming WORLDDRIVE_DEVICE, when the container sees none (run it with --gpus, or
# set WORLDDRIVE_DEVICE=cpu). The CUDA wheels bundle the CUDA runtime; the host needs the NVIDIA
# driver and container toolkit.
#
# The shipped checkpoint (checkpoints/, e.g. checkpoints/worlddrive-cpu) is copied in when the build
# context has one; without it the service serves a random-init model and says so in its log.
# The same image runs the simulation workers: `docker run ... --entrypoint worlddrive worlddrive:cpu worker`.

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

# --- 1. build: a virtual environment with torch (CPU or CUDA build) and the project ------------------
FROM ${PYTHON_IMAGE} AS build
ARG VARIANT=cpu
ARG TORCH_VERSION=2.13.0
ARG CUDA_WHEELS=cu128
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
# torch first and pinned: from the CPU wheel index for VARIANT=cpu (a plain `pip install torch` pulls
# a multi-GB CUDA build), from the CUDA index for VARIANT=cuda.
RUN case "$VARIANT" in \
      cpu)  pip install "torch==${TORCH_VERSION}" --index-url https://download.pytorch.org/whl/cpu ;; \
      cuda) pip install "torch==${TORCH_VERSION}" --index-url "https://download.pytorch.org/whl/${CUDA_WHEELS}" ;; \
      *)    echo "VARIANT must be cpu or cuda, got $VARIANT" >&2; exit 1 ;; \
    esac
WORKDIR /src
COPY pyproject.toml README.md ./
COPY model ./model
COPY service ./service
COPY worker ./worker
COPY worlddrive ./worlddrive
RUN pip install . && pip check && worlddrive --help > /dev/null

# --- 2. checkpoint: checkpoints/ from the context if present (an empty directory otherwise) ----------
FROM ${PYTHON_IMAGE} AS checkpoint
WORKDIR /stage
# `checkpoint[s]` matches nothing when the context has no checkpoints/; the always-present
# pyproject.toml keeps COPY from failing on an empty match and is removed again.
COPY pyproject.toml checkpoint[s] ./checkpoints/
RUN rm ./checkpoints/pyproject.toml

# --- 3. runtime: the venv, the checkpoint, a non-root user -------------------------------------------
FROM ${PYTHON_IMAGE} AS runtime
ARG VARIANT=cpu
LABEL org.opencontainers.image.title="WorldDrive" \
      org.opencontainers.image.description="WorldDrive world-model planner: /plan and /simulate over HTTP" \
      org.opencontainers.image.licenses="Apache-2.0" \
      io.worlddrive.variant="${VARIANT}"
RUN apt-get update \
    && apt-get install -y --no-install-recommends libgomp1 \
    && rm -rf /var/lib/apt/lists/* \
    && useradd --create-home --uid 10001 --shell /usr/sbin/nologin worlddrive
COPY --from=build /opt/venv /opt/venv
WORKDIR /app
COPY --from=checkpoint --chown=worlddrive:worlddrive /stage/checkpoints ./checkpoints
RUN mkdir -p /app/data && chown worlddrive:worlddrive /app/data
ENV PATH=/opt/venv/bin:$PATH \
    PYTHONUNBUFFERED=1 \
    WORLDDRIVE_DATA_DIR=/app/data \
    WORLDDRIVE_DEVICE=${VARIANT}
USER worlddrive
EXPOSE 8000
VOLUME ["/app/data"]
HEALTHCHECK --interval=15s --timeout=5s --start-period=180s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/readyz', timeout=4).status != 200)"]
ENTRYPOINT ["worlddrive", "serve"]
CMD ["--host", "0.0.0.0", "--port", "8000"]
