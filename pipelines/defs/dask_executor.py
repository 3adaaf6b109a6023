"""dagster-dask's executor, with each step's task named by its run.

Upstream (dagster-dask 0.29) submits a step as the dask task ``<job>.<step>``. Dask treats tasks of one key as one
task, so when two runs of the same job share a cluster (two robot partitions side by side, the point of a
cluster), the second run's steps get the first run's results and never run: measured with three partitions of
``xembody_recordings`` on a two-worker cluster, only the first partition was ingested, and all three runs
reported success. Here the key is ``<job>.<run id>.<step>``; everything else is upstream's: the same config
schema, the same worker function, steps submitted level by level with their dependencies.
"""

from __future__ import annotations

import dask.distributed
from dagster import executor, multiple_process_executor_requirements
from dagster._core.errors import raise_execution_interrupts
from dagster._core.events import DagsterEvent
from dagster._core.execution.context.system import PlanOrchestrationContext
from dagster._core.execution.plan.plan import ExecutionPlan
from dagster._utils import iterate_with_context
from dagster_dask.executor import DaskExecutor, dask_executor, get_dask_resource_requirements, query_on_dask_worker


def task_key(job_name: str, run_id: str, step_key: str) -> str:
    """The dask task of one step of one run: unique across runs that share a cluster."""
    return f"{job_name}.{run_id}.{step_key}"


class RunScopedDaskExecutor(DaskExecutor):
    def execute(self, plan_context: PlanOrchestrationContext, execution_plan: ExecutionPlan):
        if self.cluster_type not in ("existing", "local"):
            yield from super().execute(plan_context, execution_plan)  # other cluster kinds: upstream as it is
            return
        if not plan_context.instance.is_persistent:
            raise ValueError("the dask executor needs a persistent Dagster instance (set DAGSTER_HOME)")
        job_name, run = plan_context.job_name, plan_context.dagster_run
        if self.cluster_type == "existing":
            cluster = self.cluster_configuration["address"]
        else:
            cluster = dask.distributed.LocalCluster(**self.build_dict(job_name))
        instance_ref = plan_context.instance.get_ref()
        with dask.distributed.Client(cluster) as client:
            futures, by_step = [], {}
            for level in execution_plan.get_steps_to_execute_by_level():
                for step in level:
                    deps = [by_step[k] for inp in step.step_inputs for k in inp.dependency_keys]
                    future = client.submit(
                        query_on_dask_worker,
                        deps,
                        plan_context.reconstructable_job,
                        run,
                        plan_context.run_config,
                        [step.key],
                        instance_ref,
                        execution_plan.known_state,
                        key=task_key(job_name, run.run_id, step.key),
                        resources=get_dask_resource_requirements(step.tags),
                    )
                    futures.append(future)
                    by_step[step.key] = future
            done = dask.distributed.as_completed(futures, with_results=True)
            for _, events in iterate_with_context(raise_execution_interrupts, done):
                for event in events:
                    if not isinstance(event, DagsterEvent):
                        raise TypeError(f"a dask worker returned {type(event).__name__}, not a DagsterEvent")
                    yield event


@executor(name="dask", requirements=multiple_process_executor_requirements(), config_schema=dask_executor.config_schema)
def run_scoped_dask_executor(init_context):
    """Each step a task on a ``dask.distributed`` cluster (``cluster: {existing: {address: ...}}`` or ``local``),
    its task named by its run, so runs of one job share a cluster safely."""
    ((cluster_type, cluster_configuration),) = init_context.executor_config["cluster"].items()
    return RunScopedDaskExecutor(cluster_type, cluster_configuration)
