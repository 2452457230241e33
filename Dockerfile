# The Saroa trajectory service image: the service and the simulated arm share it.
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends iproute2 && rm -rf /var/lib/apt/lists/*
WORKDIR /opt/saroa
COPY pyproject.toml README.md ./
COPY planning ./planning
COPY drivers ./drivers
COPY safety ./safety
COPY service ./service
RUN pip install --no-cache-dir . && rerun analytics disable || true
ENV OPENBLAS_NUM_THREADS=1 PYTHONUNBUFFERED=1
ENTRYPOINT ["saroa"]
