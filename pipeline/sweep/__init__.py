"""Virtual-patient cohort sweeps of the closed loop on dask.distributed."""
