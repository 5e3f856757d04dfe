# Services of this project for machines with a Docker engine. Today: the sample-clip job.
# The labeling service, agent worker and scripted teacher join here as they are built.
# Set TORCH_INDEX_URL to PyTorch's CPU wheel index to keep the image free of CUDA.
services:
  demo:
    build:
      context: .
      args:
        TORCH_INDEX_URL: ${TORCH_INDEX_URL:-}
    command: ["ubp2", "demo", "--out", "/data/samples"]
    volumes:
      - ./data:/data
