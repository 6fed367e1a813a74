# Placeholder until the deployment issue: a CPU image that runs the service.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY model ./model
COPY service ./service
COPY worker ./worker
COPY worlddrive ./worlddrive
RUN pip install --no-cache-dir torch==2.13.0 && pip install --no-cache-dir .
EXPOSE 8000
CMD ["worlddrive", "serve", "--host", "0.0.0.0", "--port", "8000"]
