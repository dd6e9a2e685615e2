"""``python -m twip_hil`` and the ``twip-hil`` script.

Stop signals are caught first, before the command line's heavy imports: a Ctrl-C in the
first moments of ``twip-hil run`` then ends the run the safe way instead of with a
traceback (``twip_hil.host.signals``; the other commands get Python's handling back). Once
the command is done they are ignored, so that one arriving while the interpreter exits
cannot turn a finished run's exit status into death by signal.
"""


def main() -> None:
    from twip_hil.host import signals

    signals.catch()
    try:
        from twip_hil.cli import main as cli_main

        cli_main()
    finally:
        signals.ignore()


if __name__ == "__main__":
    main()
