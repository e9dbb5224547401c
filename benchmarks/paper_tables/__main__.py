"""``python -m benchmarks.paper_tables``: see the package's docstring and ``--help``."""
from benchmarks.paper_tables.cli import main

if __name__ == "__main__":  # a worker process (spawn) imports this module without running it
    main()
