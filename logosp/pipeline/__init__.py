"""The job runner: one sequence of stages for every job (the demo, the dataset jobs, your
own scans) over a scene store; ``logosp run`` and ``jobs/*.py`` call it."""

from logosp.pipeline.demo import run_demo
from logosp.pipeline.job import JobPlan, JobSpec, plan_job
from logosp.pipeline.runner import JobResult, run_job

__all__ = ["JobPlan", "JobResult", "JobSpec", "plan_job", "run_demo", "run_job"]
