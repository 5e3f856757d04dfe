# The same services as `ubp2 demo`, for machines with a Docker engine. All share the volume
# `data` (SQLite file, clips, the agent's checkpoints). Read against `ubp2 --help`.
#
#   docker compose run --rm service python -m backend token create --name agent --role agent
#   docker compose run --rm service python -m backend token create --name alice --role annotator
#   export UBP2_AGENT_TOKEN=...            # the first token printed
#   docker compose up service agent        # then open http://localhost:8000/annotate
#   docker compose --profile teacher up    # with UBP2_TEACHER_TOKEN (role teacher) set too
#   docker compose --profile demo up demo  # or: everything in one container, like `make demo`
#   docker compose run --rm service python -m backend clips prune   # e.g. daily, from cron
#
# Set TORCH_INDEX_URL to PyTorch's CPU wheel index to keep the image free of CUDA.
x-image: &image
  build:
    context: .
    args:
      TORCH_INDEX_URL: ${TORCH_INDEX_URL:-}
  image: ubp2:latest
  volumes:
    - data:/data

services:
  service:
    <<: *image
    command: ["python", "-m", "backend", "serve", "--host", "0.0.0.0", "--port", "8000"]
    environment:
      UBP2_DATA_DIR: /data/service
      # UBP2_DATABASE_URL: postgresql+psycopg://ubp2:secret@postgres/ubp2
    ports:
      - "8000:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import httpx; httpx.get('http://127.0.0.1:8000/api/health').raise_for_status()"]
      interval: 5s
      retries: 12

  agent:
    <<: *image
    command: ["ubp2", "agent", "--server", "http://service:8000", "--task", "door-close-v3",
              "--out", "/data/agent", "--threads", "2", "--no-progress"]
    environment:
      UBP2_TOKEN: ${UBP2_AGENT_TOKEN:-set UBP2_AGENT_TOKEN}
    depends_on:
      service:
        condition: service_healthy
    restart: on-failure  # resumes from /data/agent/checkpoint

  teacher:
    <<: *image
    profiles: ["teacher"]
    command: ["ubp2", "teacher", "--server", "http://service:8000", "--teacher", "oracle",
              "--pace", "0.5"]
    environment:
      UBP2_TOKEN: ${UBP2_TEACHER_TOKEN:-set UBP2_TEACHER_TOKEN}
    depends_on:
      service:
        condition: service_healthy
    restart: on-failure

  demo:
    <<: *image
    profiles: ["demo"]
    command: ["ubp2", "demo", "--host", "0.0.0.0", "--data-dir", "/data/demo"]
    ports:
      - "8000:8000"

volumes:
  data:
