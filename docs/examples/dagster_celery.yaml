# Run config of `xembody_recordings` (one robot partition per run) and `xembody_main` on Celery workers
# with the dagster-celery executor; the instance beside it is dagster_celery_instance.yaml.
# docs/scale-out.md explains both; tests/pipelines/defs/test_scale_out.py validates both with Dagster against
# the real job, and this file the way a worker reads it. Hosts are examples to replace.
#
# Each worker machine (the repository after `uv sync --locked`, DAGSTER_HOME with the instance file,
# the XEMBODY_CELERY_* variables set) reads the `execution` block of this same file:
#   uv run dagster-celery worker start -A dagster_celery.app -y docs/examples/dagster_celery.yaml
# One run per robot partition:
#   dagster job launch -m pipelines.definitions -j xembody_recordings -c docs/examples/dagster_celery.yaml \
#       --tags '{"dagster/partition": "panda"}'
execution:
  config:
    broker: {env: XEMBODY_CELERY_BROKER} # e.g. pyamqp://guest@rabbitmq.example.com:5672//
    backend: {env: XEMBODY_CELERY_BACKEND} # e.g. redis://redis.example.com:6379/0
    config_source:
      worker_prefetch_multiplier: 1 # a step is minutes of Drake or training: one at a time per worker slot
      task_acks_late: true
resources:
  storage:
    config:
      root: s3://xembody-data/xembody
      cache: /var/cache/xembody # the same path on every worker (ingest_report.json records absolute paths)
      storage_options:
        endpoint_url: http://minio.example.com:9000
  mlflow:
    config:
      tracking_uri: http://mlflow.example.com:5000
  dataset:
    config:
      profile: small
