"""Print the installed versions of the project's dependencies beside the tested ones.

    python tools/versions.py                        # against constraints/tested.txt
    python tools/versions.py constraints/lowest.txt
    python tools/versions.py --freeze > constraints/tested.txt   # record this environment

CI (``.ci/run``) prints this after installing, so its log says which versions the suite ran
with and where they differ from the last recorded run. It never fails on a difference: CI
installs what a fresh ``pip install -e ".[test]"`` gets today, on purpose.
"""

from __future__ import annotations

import platform
import re
import sys
from datetime import date
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _canon(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _direct() -> list[str]:
    """The project's direct dependencies, the test and docs extras included."""
    reqs = metadata.requires("facemocap_jax") or []
    names = []
    for r in reqs:
        m = re.match(r"\s*([A-Za-z0-9_.\-]+)", r)
        if m and _canon(m.group(1)) not in names:
            names.append(_canon(m.group(1)))
    return names


def _pinned(path: Path) -> dict[str, str]:
    out = {}
    for line in path.read_text(encoding="utf-8").splitlines():
        m = re.match(r"\s*([A-Za-z0-9_.\-]+)==([^\s;#]+)", line)
        if m:
            out[_canon(m.group(1))] = m.group(2)
    return out


def _installed() -> dict[str, str]:
    return {_canon(d.metadata["Name"]): d.version for d in metadata.distributions()
            if d.metadata["Name"]}


def main(argv: list[str]) -> int:
    installed = _installed()
    if argv[:1] == ["--freeze"]:
        print(f"# The versions of the last full passing run of the suite (README's test "
              f"command),\n# recorded on {date.today().isoformat()} with Python "
              f"{platform.python_version()} by `python tools/versions.py --freeze`.\n"
              "# Install exactly these: pip install -e \".[test]\" -c constraints/tested.txt")
        for name in sorted(installed):
            if name not in ("facemocap-jax", "uv"):
                print(f"{name}=={installed[name]}")
        return 0
    ref = Path(argv[0]) if argv else ROOT / "constraints" / "tested.txt"
    pinned = _pinned(ref) if ref.is_file() else {}
    print(f"Python {platform.python_version()}; direct dependencies (installed / {ref.name}):")
    differ = 0
    direct = _direct()
    for name in direct:
        have = installed.get(name, "-")
        want = pinned.get(name, "-")
        mark = "" if have == want else "   <- differs"
        differ += bool(mark)
        print(f"  {name:22s} {have:14s} {want}{mark}")
    print(f"{differ} of {len(direct)} differ from {ref.name}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
