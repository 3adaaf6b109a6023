# $DAGSTER_HOME/dagster.yaml of the webserver, the daemon and the Celery workers, for dagster_celery.yaml.
# Runs start as processes on the daemon's machine (the default run launcher); their steps go to the
# workers. Validated by tests/pipelines/defs/test_scale_out.py; hosts are examples to replace.
# Runs wait in a queue; at most 7 run at once (one per robot partition of a backfill).
run_queue:
  max_concurrent_runs: 7
# Run and event storage the daemon, the webserver and the workers share: dagster-postgres.
storage:
  postgres:
    postgres_db:
      hostname: postgres.example.com
      username: dagster
      password: {env: DAGSTER_PG_PASSWORD}
      db_name: dagster
      port: 5432
