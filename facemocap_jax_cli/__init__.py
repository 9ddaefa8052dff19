"""The ``facemocap`` command's entry point: parse the command line before importing the library.

``import facemocap_jax`` imports JAX (seconds); ``facemocap --help``, ``facemocap SUB --help``
and a usage error need none of it. :func:`main` loads the parser's modules
(``facemocap_jax/_cli_parser.py`` and the two it imports, which import only the standard
library at their top) by file, under their own names, without running
``facemocap_jax/__init__.py``; once the arguments parse, it imports :mod:`facemocap_jax.cli`
(which finds those modules already loaded) and runs the command.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

__all__ = ["main"]

#: The package's modules the parser needs, in import order (standard library only at their top).
_PARSER_MODULES = ("_cli_options", "_cli_live", "_cli_parser")


def _load_parser_modules():
    """``facemocap_jax._cli_parser`` (and its imports), loaded by file unless already imported."""
    name = "facemocap_jax._cli_parser"
    if name in sys.modules or "facemocap_jax" in sys.modules:
        return importlib.import_module(name)
    spec = importlib.util.find_spec("facemocap_jax")  # finds the package, runs nothing of it
    folder = Path(list(spec.submodule_search_locations or [""])[0])
    if not all((folder / f"{mod}.py").is_file() for mod in _PARSER_MODULES):
        return importlib.import_module(name)  # not plain files (a zip): the slow way
    for mod in _PARSER_MODULES:
        full = f"facemocap_jax.{mod}"
        if full in sys.modules:
            continue
        s = importlib.util.spec_from_file_location(full, folder / f"{mod}.py")
        m = importlib.util.module_from_spec(s)
        sys.modules[full] = m
        try:
            s.loader.exec_module(m)
        except BaseException:
            del sys.modules[full]
            raise
    return sys.modules[name]


def main(argv=None) -> int:
    """``facemocap``: parse ARGV (default ``sys.argv[1:]``), then import the library and run the
    command; returns the exit status (argparse exits 0 for ``--help``, 2 for a usage error)."""
    args = _load_parser_modules().build_parser().parse_args(argv)
    from facemocap_jax import cli

    return cli.run(args)


if __name__ == "__main__":
    sys.exit(main())
