"""The master, after libcosim: an execution that owns FMU instances and connections, algorithms
that decide the order of get, set and step, and observers that watch. Imports nothing above it."""
