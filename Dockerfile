# EFILN localization service: python:3.11-slim, the CPU-only torch wheel, a non-root user.
# Not built on the development machines (they have no Docker engine): tests/test_deploy.py
# checks by hand what a build would (paths, entry point, versions).
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    EFILN_MODELS_DIR=/app/models \
    EFILN_DATABASE_URL=sqlite:////data/efiln.sqlite3

WORKDIR /app

# torch first, from PyTorch's CPU index: the CUDA build from PyPI would make the image ~5 GB.
RUN pip install --index-url https://download.pytorch.org/whl/cpu torch==2.13.0

COPY pyproject.toml README.md ./
COPY efiln ./efiln
COPY training ./training
COPY service ./service
RUN pip install .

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
