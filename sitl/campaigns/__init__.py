"""The parts of ``python -m sitl.campaign`` (the CLI and the per-run task live in ``sitl/campaign.py``).

- ``spec``: one run (``RunSpec``), the axes of the case space, grids, seeded random samples, campaign TOML files;
- ``outcomes``: recovered / yaw-spin / survived / lost, each criterion a named constant (docs/campaigns.md);
- ``store``: the results CSV, appended and flushed run by run, read back for ``--resume`` and reports;
- ``engine``: the runs as tasks on dask.distributed (a loopback LocalCluster or ``--scheduler``), retried once;
- ``progress``: a progress bar with the ETA on a terminal, plain lines otherwise;
- ``replay``: the scenario and plant-airframe files and the ``python -m sitl.run`` command that replay a row;
- ``report``: ``python -m sitl.campaign report RESULTS``, markdown and figures.

Nothing here imports the autopilot (tests/test_architecture.py): the flight software is reached only by the
task function in ``sitl/campaign.py``.
"""
