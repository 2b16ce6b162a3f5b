"""The two FMUs: pythonfmu slaves wrapping ``plant`` and ``controller``, and their builder."""
