"""The benchmarks behind ``benchmark``: the radio path's rows (more move here with the rest)."""
