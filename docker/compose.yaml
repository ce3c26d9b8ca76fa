# A scheduler, N workers and one job on a mounted data folder:
#   DATA=/path/to/scans docker compose -f docker/compose.yaml up --scale worker=4
# The job reads every LAS/LAZ file in $DATA/input and writes $DATA/out.
# Tasks pass paths, not arrays, so every container mounts the data folder at
# the same path (/data).
name: urbanmodel

x-image: &image
  image: urbanmodel:0.1.0
  build:
    context: ..
    dockerfile: docker/Dockerfile
  volumes:
    - ${DATA:-./data}:/data

services:
  scheduler:
    <<: *image
    command: ["scheduler", "--host", "0.0.0.0", "--port", "8786"]
    ports:
      - "8786:8786"
      - "8787:8787"

  worker:
    <<: *image
    command: ["worker", "tcp://scheduler:8786"]
    environment:
      URBANMODEL_NTHREADS: "1"
    depends_on:
      - scheduler
    deploy:
      replicas: 2

  job:
    <<: *image
    entrypoint: ["sh", "-c"]
    command:
      - >-
        urbanmodel-entrypoint run /data/input/*.la[sz]
        --out /data/out --scheduler tcp://scheduler:8786 --no-progress
    depends_on:
      - worker
    restart: "no"
