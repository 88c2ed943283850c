"""Benchmarks that print the figures the README and docs/evaluation.md report (run with .venv/bin/python)."""
