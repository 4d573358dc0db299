# The Tomoseg image used by docker-compose.yml (API and workers; CPU torch unless the base has CUDA).
FROM python:3.11-slim
ENV PYTHONUNBUFFERED=1 HDF5_USE_FILE_LOCKING=FALSE
WORKDIR /app
COPY pyproject.toml README.md LICENSE ./
COPY algorithms ./algorithms
COPY workers ./workers
COPY service ./service
RUN pip install --no-cache-dir .
RUN useradd --create-home tomoseg && mkdir -p /data && chown tomoseg /data
USER tomoseg
VOLUME ["/data"]
EXPOSE 8000
CMD ["tomoseg", "serve", "--host", "0.0.0.0", "--port", "8000"]
