"""The DAG stages, one module each: pure functions first, the artifact adapter ``run_<stage>`` at the bottom."""
