"""The co-simulation master, the scenarios, the analysis and the command line."""
