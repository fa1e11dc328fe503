# One image per service: `--target <service>` installs only that workspace member and its deps.
FROM python:3.12-slim-bookworm AS base
RUN pip install --no-cache-dir uv
ENV UV_LINK_MODE=copy UV_COMPILE_BYTECODE=1 PATH=/app/.venv/bin:$PATH PYTHONUNBUFFERED=1
WORKDIR /app
COPY . .

FROM base AS kinematics
RUN uv sync --frozen --no-dev --package tokensteer-kinematics

FROM base AS intent
RUN uv sync --frozen --no-dev --package tokensteer-intent \
    --package tokensteer-plugin-keyboard --package tokensteer-plugin-neural-replay --package tokensteer-plugin-scripted \
    --package tokensteer-plugin-lsl

FROM base AS policy
RUN uv sync --frozen --no-dev --package tokensteer-policy

FROM base AS sim
RUN apt-get update && apt-get install -y --no-install-recommends libegl1 libopengl0 libegl-mesa0 libgl1-mesa-dri \
    && rm -rf /var/lib/apt/lists/*
RUN uv sync --frozen --no-dev --package tokensteer-sim
