"""What robustrack writes and reads: HDF5 logs, Zarr study stores, output paths, JSON."""
