"""Build hook: generates the gRPC stubs from the repository's proto/ into the
wheel, and takes the version from the crate the proto ships with.

The stubs are never hand-edited and never committed: each build runs
grpc_tools.protoc on `proto/cylindtrack/v1/tracking.proto`, so the package
cannot drift from the proto it was built from (`PROTO_SHA256` in the built
package says which).

Where the proto is found, first match wins: $CYLINDTRACK_PROTO_ROOT, a
`proto/` beside this file (an sdist carries one), the repository's `proto/`
two levels up.
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import tempfile
from pathlib import Path

from setuptools import setup
from setuptools.command.build_py import build_py
from setuptools.command.sdist import sdist

HERE = Path(__file__).resolve().parent
PROTO_FILE = "cylindtrack/v1/tracking.proto"
PACKAGE = "cylindtrack_client"


def proto_root() -> Path:
    candidates = [os.environ.get("CYLINDTRACK_PROTO_ROOT"), HERE / "proto", HERE.parent.parent / "proto"]
    for candidate in candidates:
        if candidate and (Path(candidate) / PROTO_FILE).is_file():
            return Path(candidate)
    raise SystemExit(f"cylindtrack-client: {PROTO_FILE} not found (set CYLINDTRACK_PROTO_ROOT to the proto/ folder)")


def crate_version() -> str:
    """The version of the cylindtrack crate whose proto this is: the wire
    contract changes only with a crate release, so the client follows it."""
    bundled = HERE / "VERSION"
    if bundled.is_file():
        return bundled.read_text().strip()
    cargo = HERE.parent.parent / "Cargo.toml"
    package = re.search(r"^\[package\](.*?)(?=^\[)", cargo.read_text(), re.S | re.M)
    version = package and re.search(r'^version\s*=\s*"([^"]+)"', package.group(1), re.M)
    if not version:
        raise SystemExit(f"cylindtrack-client: no [package] version in {cargo}")
    return version.group(1)


def generate(out_package: Path) -> None:
    from grpc_tools import protoc

    root = proto_root()
    well_known = Path(protoc.__file__).parent / "_proto"
    with tempfile.TemporaryDirectory(prefix="cylindtrack-stubs-") as tmp:
        argv = [
            "grpc_tools.protoc",
            f"-I{root}",
            f"-I{well_known}",
            f"--python_out={tmp}",
            f"--pyi_out={tmp}",
            f"--grpc_python_out={tmp}",
            PROTO_FILE,
        ]
        if protoc.main(argv) != 0:
            raise SystemExit(f"cylindtrack-client: grpc_tools.protoc failed on {root / PROTO_FILE}")
        generated = Path(tmp) / "cylindtrack" / "v1"
        target = out_package / "_proto"
        target.mkdir(parents=True, exist_ok=True)
        for name in ("tracking_pb2.py", "tracking_pb2.pyi", "tracking_pb2_grpc.py"):
            text = (generated / name).read_text()
            # protoc writes absolute imports of the proto's own package; inside
            # the client package they must be relative.
            text = text.replace("from cylindtrack.v1 import tracking_pb2", "from . import tracking_pb2")
            (target / name).write_text(text)
        (target / "__init__.py").write_text('"""Generated from proto/ at build time; do not edit."""\n')
    digest = hashlib.sha256((root / PROTO_FILE).read_bytes()).hexdigest()
    (out_package / "_build_info.py").write_text(
        "# Written by setup.py when the package was built.\n"
        f'__version__ = "{crate_version()}"\n'
        f'PROTO_FILE = "{PROTO_FILE}"\n'
        f'PROTO_SHA256 = "{digest}"\n'
    )


class BuildWithStubs(build_py):
    def run(self):
        super().run()
        generate(Path(self.build_lib) / PACKAGE)


class SdistWithProto(sdist):
    """An sdist builds without the repository: it carries the proto and the
    version."""

    def make_release_tree(self, base_dir, files):
        super().make_release_tree(base_dir, files)
        source = proto_root() / PROTO_FILE
        dest = Path(base_dir) / "proto" / PROTO_FILE
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(source, dest)
        (Path(base_dir) / "VERSION").write_text(crate_version() + "\n")


setup(version=crate_version(), cmdclass={"build_py": BuildWithStubs, "sdist": SdistWithProto})
