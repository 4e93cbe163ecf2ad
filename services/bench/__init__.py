"""Benchmarks behind `semmap bench ...`: each prints one JSON object per result line with --json."""
