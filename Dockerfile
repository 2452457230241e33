# The Saroa trajectory service image: the service and the simulated arm share it.
# Every step fails the build if it fails (no "or true" fallbacks).
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends iproute2 \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/saroa
COPY pyproject.toml README.md ./
COPY planning ./planning
COPY drivers ./drivers
COPY safety ./safety
COPY service ./service
RUN pip install --no-cache-dir .
RUN rerun analytics disable
ENV OPENBLAS_NUM_THREADS=1 PYTHONUNBUFFERED=1
ENTRYPOINT ["saroa"]
