# The image every service of deploy/compose.yaml runs in: the project installed in a virtual environment on a
# Python base. BASE_IMAGE is the pinned Python slim image by default; any Debian-like image with python3 and
# its venv module works (the container test builds one locally with mmdebstrap: there is no registry there).
ARG BASE_IMAGE=python:3.11.11-slim-bookworm
FROM ${BASE_IMAGE}

ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    OPENBLAS_NUM_THREADS=1 \
    OMP_NUM_THREADS=1 \
    MKL_NUM_THREADS=1 \
    VIRTUAL_ENV=/opt/venv \
    PATH=/opt/venv/bin:$PATH

# Pinocchio's wheels need the OpenMP runtime, which slim and minimal Debian images leave out.
RUN if ! ldconfig -p | grep -q libgomp.so.1; then \
        apt-get update && apt-get install -y --no-install-recommends libgomp1 && rm -rf /var/lib/apt/lists/*; \
    fi

WORKDIR /app
# Where the package index is reached through a proxy with its own CA, pass the CA bundle as the build secret
# pip_cert (`--secret id=pip_cert,src=/etc/ssl/certs/ca-certificates.crt`); without it pip uses the image's CAs.
# The dependencies first, from pyproject.toml alone (and the build backend, as the project builds without isolation):
# a change of the sources then rebuilds only the last layer.
COPY pyproject.toml README.md LICENSE ./
RUN --mount=type=secret,id=pip_cert \
    if [ -s /run/secrets/pip_cert ]; then export PIP_CERT=/run/secrets/pip_cert; fi \
    && python3 -m venv /opt/venv \
    && python -c "import subprocess, sys, tomllib; deps = tomllib.load(open('pyproject.toml', 'rb'))['project']['dependencies']; \
sys.exit(subprocess.call([sys.executable, '-m', 'pip', 'install', '--no-cache-dir', 'setuptools>=68', *deps]))"
COPY common ./common
COPY services ./services
COPY impedance_stack ./impedance_stack
COPY deploy ./deploy
# The compiled kernels (numba) are compiled here, once, into a cache the services then load in well under a second
# (compiling them at a service's start takes tens of seconds on a small machine).
ENV NUMBA_CACHE_DIR=/opt/numba-cache
RUN --mount=type=secret,id=pip_cert \
    if [ -s /run/secrets/pip_cert ]; then export PIP_CERT=/run/secrets/pip_cert; fi \
    && pip install --no-cache-dir --no-deps --no-build-isolation . \
    && useradd --uid 1000 --create-home stack \
    && mkdir -p /recordings && chown stack /recordings \
    && python -c "from common.robot_model import load_pinocchio; from services.controller.core import ImpedanceController; \
from services.ft_estimator.core import FtEstimator; m = load_pinocchio(); ImpedanceController(m); FtEstimator(m)" \
    && chown -R stack /opt/numba-cache
USER stack

# Each service in compose.yaml gives its own command; this default is the router.
CMD ["python", "-m", "services.router", "--listen", "tcp/0.0.0.0:7447"]
