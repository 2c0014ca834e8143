"""The ``morphcomp`` command. Each subcommand is a module ``morphcomp.commands.<name>`` with a
``register(subparsers)`` function; modules are discovered, so adding a command adds a file only.

Command modules keep their top-level imports light (no torch, EvoGym or matplotlib), so that
``morphcomp --help`` and quick commands start fast; heavy imports happen inside ``run``.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import pkgutil
import sys
from typing import NoReturn

import morphcomp.commands
from morphcomp import __version__
from morphcomp.children import protect_command_process
from morphcomp.errors import MorphcompError

_OUT_OF_SPACE = (errno.ENOSPC, errno.EDQUOT)
_UNWRITABLE = (
    errno.EACCES,
    errno.EPERM,
    errno.EROFS,
    errno.ENOTDIR,
    errno.EISDIR,
    errno.ENOENT,
    errno.ENAMETOOLONG,
)


def command_modules() -> list[str]:
    """The subcommand modules, in alphabetical order (the order ``--help`` lists them)."""
    return sorted(
        f"morphcomp.commands.{info.name}"
        for info in pkgutil.iter_modules(morphcomp.commands.__path__)
        if not info.name.startswith("_")
    )


class _OneLineParser(argparse.ArgumentParser):
    """Reports a bad argument in one line, as every other error is, pointing at ``--help``
    instead of printing the usage first."""

    def error(self, message: str) -> NoReturn:
        text = " ".join(message.split())
        self.exit(2, f"{self.prog}: error: {text} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _OneLineParser(
        prog="morphcomp",
        description="Morphological vs. control complexity of EvoGym soft robots.",
    )
    parser.add_argument("--version", action="version", version=f"morphcomp {__version__}")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module_name in command_modules():
        importlib.import_module(module_name).register(subparsers)
    return parser


def entry() -> int:
    """The ``morphcomp`` command (and ``python -m morphcomp``): :func:`main` in a process whose
    Python children never import from the working folder (:mod:`morphcomp.children`)."""
    protect_command_process()
    return main()


def main(argv: list[str] | None = None) -> int:
    """Runs one command; what it prints and the exit status are the command's."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.run(args) or 0)
    except MorphcompError as err:
        print(f"morphcomp {args.command}: error: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        # A full disk or quota is the user's to fix, not a bug: every writer rolls back what it had
        # half-written (temporary files and folders), so running the command again resumes.
        if err.errno in _OUT_OF_SPACE:
            where = f" writing {err.filename}" if err.filename else ""
            print(
                f"morphcomp {args.command}: error: {err.strerror}{where}: free space and run the command again",
                file=sys.stderr,
            )
            return 2
        # So is a path that cannot be written: a read-only or virtual file system, a folder under a
        # file, no permission.
        if err.errno in _UNWRITABLE and err.filename:
            print(
                f"morphcomp {args.command}: error: {err.filename}: {err.strerror}: check the path "
                "(an --out must be somewhere you can write)",
                file=sys.stderr,
            )
            return 2
        raise
    except KeyboardInterrupt:
        print(f"morphcomp {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (`morphcomp analyze X | head`); stop quietly, as other tools do.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141


if __name__ == "__main__":
    sys.exit(entry())
