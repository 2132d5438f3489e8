# Slim CPU image of comat. Build: docker build -t comat .   Run: docker run --rm comat comat --help
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 OMP_WAIT_POLICY=PASSIVE COMAT_HOME=/home/comat/.comat \
    MUJOCO_GL=disable

RUN useradd --create-home --uid 10001 comat
WORKDIR /app
COPY pyproject.toml README.md ./
COPY comat_core ./comat_core
COPY service ./service
COPY client ./client
RUN pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu \
    && pip install --no-cache-dir .

USER comat
ENTRYPOINT []
CMD ["comat", "--help"]
