"""Step-size studies: the grid of runs, running them on Dask, convergence, passivity, reports."""
