"""The paper's closed loop on the master: scenarios, one run, its analysis, reports and figures."""
