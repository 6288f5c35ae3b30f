"""The `collect` command line, a module per command group. Thin: parse, load config, build, run.

Every expected failure (bad config, unknown task, unwritable folder, unreadable file) is one line
on stderr and exit code 2; no traceback.
"""

import importlib
import sys

from collect.cli.common import app, err_console

# Each module registers its commands; `collect --help` lists them in the order a lab works.
for _module in ("record", "calibrate", "doctor", "study", "eval", "train", "bench"):
    importlib.import_module(f"collect.cli.{_module}")

__all__ = ["app", "main"]


def main() -> None:
    from collect.interrupt import Terminated, install

    install()
    try:
        app()
    except Terminated as exc:
        err_console.print(f"terminated ({exc})")
        sys.exit(143)
    except KeyboardInterrupt:
        err_console.print("interrupted")
        sys.exit(130)


if __name__ == "__main__":
    main()
