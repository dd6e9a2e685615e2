"""Every benchmark, one after another: ``python -m benchmarks`` (from the repository root).

ALL = ("gx1", "epos", "controller", "log", "loop", "live", "emulator", "sweep")
"""

import importlib
import sys

ALL = ("gx1", "epos", "controller", "log", "loop", "live", "emulator", "sweep")


def main() -> None:
    names, sys.argv[1:] = sys.argv[1:] or list(ALL), []  # each benchmark runs its defaults
    unknown = [n for n in names if n not in ALL]
    if unknown:
        sys.exit(f"unknown benchmark {', '.join(unknown)}: choose from {', '.join(ALL)}")
    for name in names:
        print(f"== {name}", flush=True)
        importlib.import_module(f"benchmarks.bench_{name}").main()
        print(flush=True)


main()
