# $DAGSTER_HOME/dagster.yaml of the webserver, the daemon and every run pod, for dagster_k8s.yaml (the
# Dagster Helm chart writes the same keys from its values: runLauncher, runCoordinator, postgresql).
# Validated by tests/pipelines/defs/test_scale_out.py; names are examples to replace.
# One Kubernetes Job per run: a backfill of 7 robot partitions is 7 runs, so 7 pods at once.
run_launcher:
  module: dagster_k8s
  class: K8sRunLauncher
  config:
    job_namespace: xembody
    instance_config_map: dagster-instance # a ConfigMap holding this file as dagster.yaml, mounted in each run pod
    dagster_home: /opt/dagster/dagster_home
    service_account_name: dagster
    load_incluster_config: true
    job_image: registry.example.com/xembody:0.1.0 # the repository with `uv sync --locked` run in it
    image_pull_policy: IfNotPresent
    # AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY for the s3:// storage root, as a Kubernetes secret
    env_secrets: [xembody-s3-credentials]
    env_vars:
      - XEMBODY_PROFILE=small
      - XEMBODY_DATA=s3://xembody-data/xembody
      - XEMBODY_MLFLOW_URI=http://mlflow.xembody.svc.cluster.local:5000
      - XEMBODY_EXECUTOR=k8s
    resources:
      requests: {cpu: "2", memory: 8Gi}
      limits: {memory: 16Gi}
# Runs wait in a queue; at most 7 run at once (one per robot partition of a backfill).
run_queue:
  max_concurrent_runs: 7
# Run and event storage every pod shares (a sqlite DAGSTER_HOME is one machine's): dagster-postgres.
storage:
  postgres:
    postgres_db:
      hostname: dagster-postgresql.xembody.svc.cluster.local
      username: dagster
      password: {env: DAGSTER_PG_PASSWORD}
      db_name: dagster
      port: 5432
