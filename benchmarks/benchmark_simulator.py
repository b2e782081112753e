"""Simulator throughput benchmark; the code lives in ``warpmuscle.bench.throughput`` so that
``warpmuscle bench throughput`` works after a plain install. Run:
``python benchmarks/benchmark_simulator.py [--quick] [--device cpu|cuda] [--json out.json]``."""

from warpmuscle.bench.throughput import SimulatorSuite, main  # noqa: F401  (asv finds the suite here)

if __name__ == "__main__":
    main()
