"""What the stages' assets and checks share: the eager asset of a group, the blocking check and its verdict."""

from collections.abc import Callable, Sequence
from typing import Any

from dagster import AssetCheckResult, AssetCheckSeverity, AutomationCondition, MetadataValue, asset, asset_check


def stage_asset(group: str, deps: Sequence[Any], description: str, **kwargs: Any) -> Callable:
    """``@asset`` of the group ``group`` that materializes eagerly once its ``deps`` change (every stage
    downstream of the recordings); ``kwargs`` go to ``@asset`` as they are."""
    return asset(
        deps=list(deps),
        group_name=group,
        automation_condition=AutomationCondition.eager(),
        description=description,
        **kwargs,
    )


def blocking_check(asset_def: Any, description: str, **kwargs: Any) -> Callable:
    """``@asset_check`` on ``asset_def`` that blocks everything downstream of it when it fails."""
    return asset_check(asset=asset_def, blocking=True, description=description, **kwargs)


def json_metadata(metadata: dict[str, Any]) -> dict[str, Any]:
    """``metadata`` with each list and dict value shown as JSON in the UI."""
    return {k: MetadataValue.json(v) if isinstance(v, (list, dict)) else v for k, v in metadata.items()}


def check_result(passed: bool, **metadata: Any) -> AssetCheckResult:
    """A blocking check's verdict (severity ERROR), lists and dicts of ``metadata`` shown as JSON."""
    return AssetCheckResult(passed=bool(passed), severity=AssetCheckSeverity.ERROR, metadata=json_metadata(metadata))
