# Slim CPU image of comat running the planning service (REST on 8000, gRPC on 50051).
#   docker build -t comat .
#   docker run --rm -p 8000:8000 -p 50051:50051 -v comat-home:/home/comat/.comat comat
# Other commands: docker run --rm comat comat --help
# Extras: docker build --build-arg EXTRAS=otel -t comat .   (comat-serve --otel's OpenTelemetry exporter)
FROM python:3.11-slim
ARG EXTRAS=""

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_DISABLE_PIP_VERSION_CHECK=1 \
    OMP_WAIT_POLICY=PASSIVE COMAT_HOME=/home/comat/.comat MUJOCO_GL=disable

RUN useradd --create-home --uid 10001 comat
WORKDIR /app

# torch first, from the CPU index, in its own layer: it is most of the image and changes least often
RUN pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu

COPY pyproject.toml setup.py README.md ./
COPY comat_wire ./comat_wire
COPY comat_core ./comat_core
COPY service ./service
COPY client ./client
COPY comat_eval ./comat_eval
COPY comat_lab ./comat_lab
# The install compiles the planner's native CPU kernel (one library, a code path per CPU level); the compiler
# goes again in the same layer: the installed kernel needs none at run time
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev \
    && pip install --no-cache-dir ".${EXTRAS:+[$EXTRAS]}" \
    && apt-get purge -y --auto-remove gcc libc6-dev && rm -rf /var/lib/apt/lists/*

USER comat
RUN mkdir -p "$COMAT_HOME"
EXPOSE 8000 50051
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import os, sys, urllib.request; port = os.environ.get('COMAT_HTTP_PORT', '8000'); sys.exit(0 if urllib.request.urlopen(f'http://127.0.0.1:{port}/healthz', timeout=4).status == 200 else 1)"]

ENTRYPOINT []
CMD ["comat-serve", "--host", "0.0.0.0"]
