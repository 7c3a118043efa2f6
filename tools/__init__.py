"""Command-line entry points and offline tools (figures, benchmarks)."""
