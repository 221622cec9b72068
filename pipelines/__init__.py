"""End-to-end compositions of stages, one short script per job."""
