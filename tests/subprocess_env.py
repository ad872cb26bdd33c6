"""The environment the tests' subprocesses run in (CLI runs, experiment scripts, distributed and
sharded workers).

- One persistent compilation cache for all of them: a resumed or repeated process reuses what an
  earlier one compiled (JAX compilation, not test logic, is the time cost on a 2-core CPU).
- Unless XLA_FLAGS is already set: XLA's CPU backend without LLVM's optimisation passes, the flags
  `experiments/paper_tables.py --tiny` uses (TINY_XLA_FLAGS). These tests run a pipeline end to end
  (files written, flags refused, a resumed run equal to its uninterrupted twin, two processes equal
  to one), each comparison between programs compiled with the same flags, and the flags cut their
  compile time by roughly half (cold, on the 2-core dev CPU: test_command_oracle_tiny alone
  216 -> 92 s; the whole suite from a fresh clone 110 -> 72 min).
  conftest.py sets the same flags for the in-process tests. A test that compares two different
  programs step by step through contacts must keep their physics together (test_env's
  reference-rate test hands one env's physics to the other after every step): another summation
  order moves a foot to the other side of a contact threshold (measured: at -O0 the two envs'
  rewards part by 4.5e-4 at the third step when left to run apart, by 2e-7 with XLA's defaults).
"""

from __future__ import annotations

import importlib.util
import os
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CACHE = Path(tempfile.gettempdir()) / "mjx_guidedog_test_jax_cache"


def _tiny_xla_flags() -> str:
    spec = importlib.util.spec_from_file_location("_paper_tables", REPO / "experiments" / "paper_tables.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.TINY_XLA_FLAGS


FAST_COMPILE_XLA_FLAGS = _tiny_xla_flags()
ENV = {**os.environ, "JAX_PLATFORMS": "cpu", "JAX_COMPILATION_CACHE_DIR": str(CACHE),
       "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0", "PYTHONUNBUFFERED": "1",
       "XLA_FLAGS": os.environ.get("XLA_FLAGS") or FAST_COMPILE_XLA_FLAGS,
       "PYTHONPATH": os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH", "")) if p)}
