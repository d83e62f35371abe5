"""The benchmark protocols: reading ground truth and prediction files (files), running a trained
run's networks on a benchmark's frames (checkpoint), scoring each task (benchmarks) and the
synthetic world's held-out protocol (synthetic). The metrics themselves are epc.metrics."""
