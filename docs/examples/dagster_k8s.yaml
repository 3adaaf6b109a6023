# Run config of `xembody_recordings` (one robot partition per run) and `xembody_main` on Kubernetes with
# the dagster-k8s executor; the instance beside it is dagster_k8s_instance.yaml. docs/scale-out.md
# explains both; tests/pipelines/defs/test_scale_out.py validates both with Dagster against the real job.
# Hosts, namespace and secrets are examples to replace.
#
#   dagster job launch -m pipelines.definitions -j xembody_recordings -c docs/examples/dagster_k8s.yaml \
#       --tags '{"dagster/partition": "panda"}'        # one run per robot; queued runs start in parallel
#
# A backfill (UI, or `dagster job backfill -j xembody_recordings --all`) takes no run config: its runs
# use the executor's defaults (image, namespace, environment of the run launcher) and the resources'
# environment variables (XEMBODY_DATA, XEMBODY_MLFLOW_URI, ...).
execution:
  config:
    # k8s_job_executor: each step (the asset and its blocking manifest check) in its own pod
    job_namespace: xembody
    max_concurrent: 2
    env_secrets: [xembody-s3-credentials]
    step_k8s_config:
      container_config:
        resources:
          requests: {cpu: "2", memory: 8Gi}
          limits: {memory: 16Gi}
resources:
  storage:
    config:
      root: s3://xembody-data/xembody
      cache: /var/cache/xembody # the same path in every pod (ingest_report.json records absolute paths)
      storage_options:
        # any fsspec/s3fs option; an S3-compatible server (MinIO, Ceph) needs its endpoint:
        endpoint_url: http://minio.xembody.svc.cluster.local:9000
  mlflow:
    config:
      tracking_uri: http://mlflow.xembody.svc.cluster.local:5000
  dataset:
    config:
      profile: small
