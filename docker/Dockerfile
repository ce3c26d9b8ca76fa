# urbanmodel: one image for the Dask scheduler, the workers and the CLI.
# Build from the repository root:  docker build -f docker/Dockerfile -t urbanmodel .
FROM python:3.11-slim

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

WORKDIR /opt/urbanmodel
# the same pinned versions the test suite runs on (constraints.txt)
COPY pyproject.toml constraints.txt README.md ./
COPY pipeline ./pipeline
COPY workers ./workers
COPY configs ./configs
COPY docker/entrypoint.sh /usr/local/bin/urbanmodel-entrypoint
RUN pip install --no-cache-dir -c constraints.txt . \
    && chmod +x /usr/local/bin/urbanmodel-entrypoint \
    && useradd --create-home --uid 1000 urban

USER urban
WORKDIR /data
EXPOSE 8786 8787
ENTRYPOINT ["urbanmodel-entrypoint"]
CMD ["--help"]
