"""The study: closed-loop runs on the testbed, output files, plots and reports."""
