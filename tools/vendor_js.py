"""Copy the three.js files the viewer needs from node_modules into facemocap_jax/_vendor/three.

Run from the repository root after ``npm ci``::

    npm ci && python tools/vendor_js.py

What it writes (all committed, shipped as package data, loaded by facemocap_jax.viewer):

- ``three.module.min.js``: the npm package's own minified module build, unchanged.
- ``addons.min.js``: GLTFLoader, OrbitControls and the BufferGeometryUtils function GLTFLoader
  imports, bundled into one ES module by esbuild (``three`` left as an external import) and
  minified; the examples/jsm sources ship unminified and import each other by relative path,
  which a page built from data: URLs cannot resolve.
- ``LICENSE`` (three.js, MIT) and ``VERSION`` (the npm version they came from).
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NODE_MODULES = ROOT / "node_modules"
THREE = NODE_MODULES / "three"
OUT = ROOT / "facemocap_jax" / "_vendor" / "three"

ADDONS = ("loaders/GLTFLoader.js", "controls/OrbitControls.js")


def main() -> int:
    if not (THREE / "package.json").is_file():
        print("node_modules/three is missing: run `npm ci` first", file=sys.stderr)
        return 1
    esbuild = NODE_MODULES / ".bin" / "esbuild"
    if not esbuild.exists():
        print("node_modules/.bin/esbuild is missing: run `npm ci` first", file=sys.stderr)
        return 1
    version = json.loads((THREE / "package.json").read_text())["version"]
    OUT.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(THREE / "build" / "three.module.min.js", OUT / "three.module.min.js")
    shutil.copyfile(THREE / "LICENSE", OUT / "LICENSE")
    with tempfile.TemporaryDirectory(dir=ROOT) as tmp:
        entry = Path(tmp) / "addons.js"
        # by file path: `--external:three` also marks every `three/...` import external
        jsm = THREE / "examples" / "jsm"
        entry.write_text("".join(
            f"export {{ {Path(a).stem} }} from {json.dumps((jsm / a).as_posix())};\n"
            for a in ADDONS
        ))
        banner = (
            f"/* three.js {version} addons (GLTFLoader, OrbitControls), "
            "MIT licence: see LICENSE */"
        )
        subprocess.run(
            [str(esbuild), str(entry), "--bundle", "--format=esm", "--minify",
             "--external:three", "--legal-comments=none", f"--banner:js={banner}",
             f"--outfile={OUT / 'addons.min.js'}"],
            check=True, cwd=ROOT,
        )
    (OUT / "VERSION").write_text(f"three {version}\n")
    for f in sorted(OUT.iterdir()):
        print(f"{f.relative_to(ROOT)}  {f.stat().st_size:,} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
