"""vprdb: a streaming map database for visual place recognition (HEAPUtil)."""

import os

# torch's OpenMP workers busy-wait between operators; beside the matcher's threads on 2 cores that
# spinning made the networks 10-20x slower inside the query loop (benchmarks/bench_pipeline.py).
# It only takes effect before torch is first imported, which vprdb does lazily.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
# `import openvino` sends a usage event to Google Analytics and keeps a client id and a usage count
# under ~/intel unless this is set: a field tool sends nothing and writes only its own cache.
# Set it to 0 before starting vprdb to let OpenVINO's telemetry run.
os.environ.setdefault("OPENVINO_TELEMETRY_OPTOUT", "1")

__version__ = "0.1.0"
