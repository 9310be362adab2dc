"""Command-line tools: `python -m experiments.run`, `.evaluate`, `.plot` (see the README)."""
