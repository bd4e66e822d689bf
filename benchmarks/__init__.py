"""Benchmarks of anymate-data: `make bench` (python -m benchmarks.run); see benchmarks/README.md."""
