"""`make bench`: every benchmark of the project in one run, one table of metric / target / measured."""

from __future__ import annotations

import argparse
import importlib
import sys
import time
import traceback

MODULES = (
    "bench.bench_transport",
    "bench.bench_simulator",
    "bench.bench_decoder",
    "bench.bench_inference",
    "bench.bench_learning",
    "bench.bench_abl1",
)


def main() -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.run_all", description=__doc__)
    parser.add_argument("modules", nargs="*", metavar="MODULE", help=f"of {', '.join(MODULES)}; default: all")
    chosen = parser.parse_args().modules
    if set(chosen) - set(MODULES):
        parser.error(f"no such benchmark: {', '.join(sorted(set(chosen) - set(MODULES)))}")
    rows: list[tuple[str, str, str]] = []
    failed = []
    for name in chosen or MODULES:
        print(f"== {name}", file=sys.stderr, flush=True)
        t0 = time.monotonic()
        try:
            rows.extend(importlib.import_module(name).run())
        except Exception:
            traceback.print_exc()
            failed.append(name)
            rows.append((name, "runs", "FAILED (see traceback above)"))
        print(f"   {name} took {time.monotonic() - t0:.0f} s", file=sys.stderr, flush=True)
    width = [max(len(r[i]) for r in [("metric", "target", "measured"), *rows]) for i in range(3)]
    line = "+".join("-" * (w + 2) for w in width)
    print(line)
    print(" | ".join(h.ljust(w) for h, w in zip(("metric", "target", "measured"), width, strict=True)))
    print(line)
    for r in rows:
        print(" | ".join(c.ljust(w) for c, w in zip(r, width, strict=True)))
    print(line)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
