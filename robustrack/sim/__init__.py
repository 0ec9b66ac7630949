"""Running the loop: chunks, numpy and JAX backends, worker pools and Dask, the run's summary."""
