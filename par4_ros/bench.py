"""par4_bench: run every benchmark module, print `name: value unit` lines, write bench.json."""
from __future__ import annotations

import argparse
import importlib
import json
import pkgutil
import sys
import traceback

from . import benchmarks


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="par4_ros benchmarks")
    parser.add_argument("--output", default="bench.json", help="where to write the figures as JSON")
    parser.add_argument("--only", action="append", default=[], help="run only these modules (repeatable)")
    args = parser.parse_args(argv)
    # every module of par4_ros.benchmarks is a benchmark with run(), but for its helpers (_name.py)
    names = sorted(info.name for info in pkgutil.iter_modules(benchmarks.__path__) if not info.name.startswith("_"))
    if args.only:
        names = [name for name in names if name in args.only]
    figures, failed = {}, []
    for name in names:
        try:
            module = importlib.import_module(f"{benchmarks.__name__}.{name}")
            for figure in module.run():
                note = f"  ({figure.note})" if figure.note else ""
                print(f"{figure.name}: {figure.value:.6g} {figure.unit}{note}", flush=True)
                figures[figure.name] = {"value": figure.value, "unit": figure.unit, "note": figure.note}
        except Exception:  # one broken benchmark must not hide the others' figures
            failed.append(name)
            traceback.print_exc()
    with open(args.output, "w", encoding="utf-8") as stream:
        json.dump(figures, stream, indent=2, sort_keys=True)
    print(f"wrote {len(figures)} figures to {args.output}")
    if failed:
        print(f"benchmarks failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
