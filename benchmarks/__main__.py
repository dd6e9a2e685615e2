"""Every benchmark, one after another: ``python -m benchmarks`` (from the repository root);
or those named, each with its defaults; or one with its own options,
``python -m benchmarks live --seconds 10``.

ALL = ("gx1", "epos", "controller", "log", "cycle", "loop", "live", "emulator", "sweep")
"""

import importlib
import inspect
import sys

ALL = ("gx1", "epos", "controller", "log", "cycle", "loop", "live", "emulator", "sweep")


def main() -> None:
    args = sys.argv[1:]
    first_option = next((i for i, a in enumerate(args) if a.startswith("-")), len(args))
    names, options = args[:first_option] or list(ALL), args[first_option:]
    unknown = [n for n in names if n not in ALL]
    if unknown:
        sys.exit(f"unknown benchmark {', '.join(unknown)}: choose from {', '.join(ALL)}")
    if options and len(names) != 1:
        sys.exit(f"options {' '.join(options)}: for one benchmark at a time")
    mains = {n: importlib.import_module(f"benchmarks.bench_{n}").main for n in names}
    if options and not inspect.signature(mains[names[0]]).parameters:
        sys.exit(f"options {' '.join(options)}: {names[0]} takes none")
    sys.argv[1:] = options
    for name, bench_main in mains.items():
        print(f"== {name}", flush=True)
        bench_main()
        print(flush=True)


main()
