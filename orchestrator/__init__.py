"""The co-simulation master and everything built on it, in layers that depend only downwards:

- ``master``: simulators (fmpy instances), algorithms, the execution, observers, the step program;
- ``runs``: the paper's closed loop as scenarios, one run, its analysis, reports, figures, reproduce;
- ``study``: step-size studies on Dask;
- ``interop``: the loop in other tools (SSP packages, libcosim);
- ``cli``: the ``rpic`` command line.

``errors`` is the one hierarchy of failures that every layer raises.
"""
