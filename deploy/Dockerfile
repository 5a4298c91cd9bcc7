# One image for every DACM service (the command picks the service).
#   docker build -f deploy/Dockerfile -t dacm:latest .
FROM python:3.11-slim
RUN useradd --system --uid 10001 --home-dir /var/lib/dacm --create-home dacm
WORKDIR /opt/dacm
COPY pyproject.toml README.md ./
COPY services ./services
COPY api ./api
RUN pip install --no-cache-dir . && rm -rf /root/.cache
USER dacm
ENV DACM_LOG__AS_JSON=true PYTHONUNBUFFERED=1
ENTRYPOINT ["dacm"]
CMD ["--help"]
