"""Run a benchmark script with JAX's compilation log on, and Python's stack dumped every few seconds: which
programs compile, for how long, and where a call that does not return is waiting.

    python benchmarks/compile_log.py [--dump-every 45] [--min-seconds 0.3] benchmarks/bench_refine.py --images 30

Prints the script's output, one line per XLA compilation of at least `--min-seconds` (milliseconds since the
start, the program, the seconds), the stack every `--dump-every` seconds (0: never), and at the end the number of
compilations and their total seconds by program.
"""

from __future__ import annotations

import argparse
import collections
import faulthandler
import logging
import re
import runpy
import sys

import jax

_COMPILED = re.compile(r"Finished XLA compilation of (.+) in ([0-9.eE+-]+) sec")


class _Compilations(logging.Handler):
    def __init__(self, min_seconds: float):
        super().__init__(logging.WARNING)
        self.min_seconds = min_seconds
        self.total: collections.Counter = collections.Counter()
        self.count: collections.Counter = collections.Counter()

    def emit(self, record: logging.LogRecord) -> None:
        m = _COMPILED.search(record.getMessage())
        if not m:
            return
        name, seconds = m.group(1), float(m.group(2))
        self.total[name] += seconds
        self.count[name] += 1
        if seconds >= self.min_seconds:
            print(f"{record.relativeCreated:9.0f} ms compiled {name} in {seconds:.3f} s", flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dump-every", type=float, default=45.0, help="seconds between stack dumps (0: none)")
    ap.add_argument("--min-seconds", type=float, default=0.3, help="print compilations at least this long")
    ap.add_argument("script")
    ap.add_argument("args", nargs=argparse.REMAINDER)
    a = ap.parse_args()
    handler = _Compilations(a.min_seconds)
    root = logging.getLogger("jax")
    root.addHandler(handler)
    root.setLevel(logging.WARNING)
    root.propagate = False  # the handler prints what is wanted; JAX's own lines are many per program
    jax.config.update("jax_log_compiles", True)
    if a.dump_every > 0:
        faulthandler.dump_traceback_later(a.dump_every, repeat=True)
    sys.argv = [a.script, *a.args]
    try:
        runpy.run_path(a.script, run_name="__main__")
    finally:
        faulthandler.cancel_dump_traceback_later()
        n, t = sum(handler.count.values()), sum(handler.total.values())
        print(f"# {n} compilations, {t:.2f} s in all; by program:")
        for name, secs in handler.total.most_common(25):
            print(f"#   {secs:7.3f} s  {handler.count[name]:3d} x  {name}")


if __name__ == "__main__":
    main()
