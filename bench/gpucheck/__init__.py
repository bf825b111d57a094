"""The GPU check's parts (``bench/gpu_check.py`` is the entry point, ``bench/gpu_check.sh`` the command):

* :mod:`gpucheck.runner`: the settings per device, the orchestration of the sections (a child
  process each, time limits within a budget) and the results files;
* :mod:`gpucheck.sections`: one function per section (env, tests, forward, accuracy, throughput,
  service, compile, tensorrt), each writing its rows to a part file as it goes;
* :mod:`gpucheck.report`: the Markdown report of a results dict.
"""

from __future__ import annotations

from pathlib import Path

#: The repository, and the entry script the runner starts each section's child process through.
REPO = Path(__file__).resolve().parents[2]
ENTRY = REPO / "bench" / "gpu_check.py"
