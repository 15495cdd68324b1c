# The image every service of deploy/compose.yaml runs in: the project installed on a pinned Python base.
FROM python:3.11.11-slim-bookworm

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    OPENBLAS_NUM_THREADS=1 \
    OMP_NUM_THREADS=1 \
    MKL_NUM_THREADS=1

WORKDIR /app
COPY pyproject.toml README.md LICENSE ./
COPY common ./common
COPY services ./services
COPY deploy ./deploy
RUN pip install --no-cache-dir . \
    && useradd --uid 1000 --create-home stack \
    && mkdir -p /recordings && chown stack /recordings
USER stack

# Each service in compose.yaml gives its own command; this default is the router.
CMD ["python", "-m", "services.router", "--listen", "tcp/0.0.0.0:7447"]
