# passive-rl image: the project installed the README's way (pip install -e .), CPU torch.
#
#   docker compose build            # or: docker build -t passive-rl:latest .
#   docker run --rm passive-rl:latest passive-rl rollout
FROM python:3.11-slim

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PASSIVE_RL_CACHE=/app/.cache/passive-rl

# gcc + libc headers: maze/native builds its 1 kHz loop kernel on first use (else the Python
# loop runs); libgl1/libglib2.0-0: MuJoCo and matplotlib; curl: health checks by hand.
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev libgl1 libglib2.0-0 curl \
    && rm -rf /var/lib/apt/lists/*

# Torch first, from the CPU wheel index, with the pin of pyproject.toml (torch>=2.4,<2.14):
# the project install below then finds it satisfied and pulls no CUDA build.
RUN pip install --index-url https://download.pytorch.org/whl/cpu "torch>=2.4,<2.14"

# The dependencies in a layer of their own, from pyproject.toml alone: a source edit then
# rebuilds only the layers below, not torch, Ray and MuJoCo.
WORKDIR /app
COPY pyproject.toml /app/
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']))" > /tmp/requirements.txt \
    && pip install -r /tmp/requirements.txt \
    && python -c "import torch, ray, mujoco, zenoh, rerun; print('torch', torch.__version__)"

COPY . /app
RUN pip install --no-deps -e . && passive-rl --help > /dev/null

# Runs (metrics, checkpoints, recordings) go to /app/runs (a volume in docker-compose.yml).
RUN useradd --create-home --uid 1000 rl && mkdir -p /app/runs /app/.cache \
    && chown -R rl:rl /app/runs /app/.cache
USER rl

CMD ["passive-rl", "--help"]
