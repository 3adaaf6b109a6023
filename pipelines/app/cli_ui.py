"""``xembody ui``: both UIs (Dagster, MLflow) on the stores the last ``xembody demo`` wrote."""

from __future__ import annotations

import argparse
from pathlib import Path

from pipelines.app.ui import DAGSTER_PORT, MLFLOW_PORT, resolve_settings, serve, state_dir


def cmd_ui(args: argparse.Namespace) -> int:
    settings = resolve_settings(data=args.data, profile=args.profile, dagster_home=args.dagster_home)
    logs = None if args.verbose else state_dir(settings.data) / "logs"
    return serve(
        settings,
        port=args.port,
        mlflow_port=args.mlflow_port,
        workspace=Path(args.workspace) if args.workspace else None,
        logs=logs,
        startup_timeout_s=args.startup_timeout,
    )


def add_commands(sub) -> None:
    u = sub.add_parser(
        "ui",
        help="start the Dagster UI (webserver + daemon) and the MLflow UI on the last demo's stores",
        description="Start `dagster dev` and `mlflow ui` on 127.0.0.1 with the data folder, profile, Dagster home "
        "and MLflow store the last `xembody demo` recorded (.xembody/last_demo.json beside the data folder); "
        "flags override the record. Ctrl-C or SIGTERM stops both.",
    )
    u.add_argument(
        "--data", default=None, help="data folder whose demo record to read (default $XEMBODY_DATA, else ./data)"
    )
    u.add_argument(
        "--profile", default=None, help="dataset profile (default: the last demo's, else $XEMBODY_PROFILE, else small)"
    )
    u.add_argument(
        "--dagster-home",
        default=None,
        help="Dagster instance folder (default: the last demo's, else $DAGSTER_HOME, else .xembody/dagster beside the data)",
    )
    u.add_argument("--port", type=int, default=DAGSTER_PORT, help=f"Dagster UI port (default {DAGSTER_PORT})")
    u.add_argument("--mlflow-port", type=int, default=MLFLOW_PORT, help=f"MLflow UI port (default {MLFLOW_PORT})")
    u.add_argument("--workspace", default=None, help="workspace.yaml (default: the repository's)")
    u.add_argument("--startup-timeout", type=float, default=300.0, help="seconds both may take to answer (default 300)")
    u.add_argument(
        "--verbose", action="store_true", help="print both servers' logs here (default: .xembody/logs/ beside the data)"
    )
    u.set_defaults(func=cmd_ui)
