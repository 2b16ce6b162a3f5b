"""The loop in other tools: SSP 1.0 packages, and libcosim as an independent master."""
