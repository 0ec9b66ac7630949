"""Entry point of a numpy simulation worker process: ``python -m robustrack._worker`` (see robustrack.simulate)."""

from robustrack.simulate import worker_main

if __name__ == "__main__":
    worker_main()
