"""vprdb: a streaming map database for visual place recognition (HEAPUtil)."""

import os

# torch's OpenMP workers busy-wait between operators; beside the matcher's threads on 2 cores that
# spinning made the networks 10-20x slower inside the query loop (benchmarks/bench_pipeline.py).
# It only takes effect before torch is first imported, which vprdb does lazily.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"
