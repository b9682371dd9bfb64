"""``python -m bench``: every benchmark, one table each."""

from __future__ import annotations

import subprocess
import sys

for mod in ("bench.scale_predict", "bench.sweep_rate", "bench.body_steps", "bench.runtime"):
    print(f"\n## {mod}\n", flush=True)
    subprocess.run([sys.executable, "-m", mod], check=True)
