"""Offline analysis of the loop: identification, its experiments, stability certificates
and the autotuner."""
