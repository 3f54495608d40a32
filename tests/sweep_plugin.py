"""A module that registers something when imported: what ``SweepRunner(imports=...)`` is for."""
import sweep_jobs

sweep_jobs.REGISTERED["plugin"] = 41.5
