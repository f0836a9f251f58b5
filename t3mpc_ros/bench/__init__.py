"""The benchmarks behind ``benchmark``: real time, compute, graph, transport floor, radio."""
