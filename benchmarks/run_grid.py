"""Fill a benchmark grid cell by cell, resumably, and write its report (the harness in ``benchmarks/harness/``).

    python benchmarks/run_grid.py --config=benchmarks/grids/pilot.json            # run what is missing
    python benchmarks/run_grid.py --config=benchmarks/grids/pilot.json --dry_run  # cells and their state
    python benchmarks/run_grid.py --config=benchmarks/grids/pilot.json --report   # tables and plots only

Needs the ``bench`` extra of a source checkout (``pip install -e ".[bench]"``); ``--help`` lists every option.
"""

from harness.run import main

if __name__ == "__main__":
    main()
