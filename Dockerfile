# EFILN: two images from one file.
#   docker build -t efiln:latest .                          the service (default target): no torch
#   docker build --target trainer -t efiln-trainer:latest . the trainer: the service's image plus torch (CPU)
FROM python:3.11-slim AS serve

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    EFILN_MODELS_DIR=/app/models \
    EFILN_DATABASE_URL=sqlite:////data/efiln.sqlite3

WORKDIR /app

COPY pyproject.toml README.md ./
COPY efiln ./efiln
COPY training ./training
COPY service ./service
# Serving runs the network in numpy: the serve extra carries no torch.
RUN pip install '.[serve]'

# The default bundle is baked in; mount a volume on /app/models to serve others.
COPY models ./models

RUN useradd --create-home --uid 10001 efiln \
    && mkdir -p /data \
    && chown -R efiln:efiln /app/models /data
USER efiln
VOLUME ["/app/models", "/data"]

EXPOSE 8000
HEALTHCHECK --interval=10s --timeout=3s --start-period=20s --retries=3 \
    CMD ["python", "-c", "import sys, urllib.request; sys.exit(urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=2).status != 200)"]

CMD ["efiln", "serve", "--host", "0.0.0.0", "--port", "8000"]

FROM serve AS trainer
USER root
# torch from PyTorch's CPU index, with the default index kept for its own
# dependencies: the CUDA build from PyPI would make the image ~5 GB.
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
RUN pip install ${TORCH_INDEX_URL:+--extra-index-url "$TORCH_INDEX_URL"} torch==2.13.0 && pip install '.[train]'
USER efiln
CMD ["efiln", "train", "--preset", "cpu", "--out", "/app/models"]

# The default target is the last stage: the service.
FROM serve
