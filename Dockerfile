# The project on Debian with Python 3.11, CPU only, set up by the same script as a bare machine.
# Build with --build-arg TORCH_INDEX_URL=<PyTorch's CPU wheel index> so pip takes the CPU build.
FROM python:3.11-slim-bookworm
ARG TORCH_INDEX_URL=""
WORKDIR /app
COPY pyproject.toml README.md ./
COPY scripts ./scripts
COPY frontend ./frontend
COPY agent ./agent
COPY backend ./backend
COPY migrations ./migrations
RUN TORCH_INDEX_URL="$TORCH_INDEX_URL" ./scripts/setup.sh && rm -rf /var/lib/apt/lists/*
ENV PATH="/app/.venv/bin:${PATH}" MUJOCO_GL=egl
EXPOSE 8000
