"""Point the ros-jazzy wheels' CMake exports and ament markers at this venv.

The wheels were built under /opt/python/cp311-cp311; their exported include directories and
parent_prefix_path markers still name it, and CMake rejects non-existent include paths.
"""
import pathlib
import sys
import sysconfig

import numpy

BUILD_PREFIX = "/opt/python/cp311-cp311"


def main(venv: str) -> None:
    prefix = pathlib.Path(venv).resolve()
    version = f"python{sys.version_info.major}.{sys.version_info.minor}"
    # Most specific first: Python headers, numpy headers, then the bare prefix.
    replacements = [
        (f"{BUILD_PREFIX}/include/python3.11", sysconfig.get_paths()["include"]),
        (f"{BUILD_PREFIX}/lib/python3.11/site-packages/numpy/_core/include", numpy.get_include()),
        (f"{BUILD_PREFIX}/lib/python3.11", str(prefix / "lib" / version)),
        (BUILD_PREFIX, str(prefix)),
    ]
    changed = 0
    for path in (prefix / "share").rglob("*"):
        if not path.is_file() or path.is_symlink():
            continue
        try:
            text = path.read_text()
        except (UnicodeDecodeError, OSError):
            continue
        if BUILD_PREFIX not in text:
            continue
        for old, new in replacements:
            text = text.replace(old, new)
        path.write_text(text)
        changed += 1
    print(f"fix_wheel_paths: {changed} files now point into {prefix}")


if __name__ == "__main__":
    main(sys.argv[1])
