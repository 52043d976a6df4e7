"""Job files (`jobs/*.yaml`), one concern a module: the YAML loader with its line marks (marks), the
pydantic schema of every key (schema), pydantic errors placed at lines and columns (pydantic_errors),
paths named in a job (paths), sweeps and samples (sweeps), the resolution of defaults, sweeps and
references into a plan (resolve) and the plan itself (plan). flowcore.batch.jobs is the entry point:
load_job / parse_job.
"""
