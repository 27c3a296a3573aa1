"""Checks that every file of the `cv2` package comes from one OpenCV distribution: ours.

pixeltable-yolox (the `bench` extra) requires `opencv-python`, which installs into the same `cv2`
folder as our `opencv-contrib-python-headless`; whichever pip writes last owns the shared files, and
at different versions the folder mixes two builds. `make setup` runs this with `--repair`, which
reinstalls our distribution's files (no dependencies) when any of them was overwritten.

    python scripts/check_opencv.py [--repair]     # exit 0: consistent; 1: files from another wheel
"""

from __future__ import annotations

import argparse
import base64
import hashlib
import subprocess
import sys
from importlib import metadata
from pathlib import Path

OURS = "opencv-contrib-python-headless"
OPENCV_DISTRIBUTIONS = (
    "opencv-python",
    "opencv-python-headless",
    "opencv-contrib-python",
    "opencv-contrib-python-headless",
)


def record_hash(path: Path, mode: str = "sha256") -> str:
    """A file's hash as a wheel's RECORD writes it: ``mode=`` and the urlsafe base64 digest, no padding."""
    digest = hashlib.new(mode, path.read_bytes()).digest()
    return f"{mode}=" + base64.urlsafe_b64encode(digest).rstrip(b"=").decode()


def foreign_files(distribution: metadata.Distribution) -> list[str]:
    """The distribution's recorded files under `cv2/` whose content on disk differs from its RECORD."""
    mismatched = []
    for file in distribution.files or []:
        if file.parts[0] != "cv2" or file.hash is None:
            continue
        path = Path(str(distribution.locate_file(file)))
        expected = f"{file.hash.mode}={file.hash.value}"
        if not path.is_file() or record_hash(path, file.hash.mode) != expected:
            mismatched.append(str(file))
    return mismatched


def installed_opencv() -> dict[str, str]:
    """Installed OpenCV distributions: name -> version."""
    found = {}
    for name in OPENCV_DISTRIBUTIONS:
        try:
            found[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return found


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repair", action="store_true", help=f"reinstall {OURS} (no deps) if files were overwritten")
    args = parser.parse_args(argv)
    installed = installed_opencv()
    if OURS not in installed:
        print(f"check_opencv: {OURS} is not installed (found: {installed or 'no OpenCV'})", file=sys.stderr)
        return 1
    mismatched = foreign_files(metadata.distribution(OURS))
    if not mismatched:
        return 0
    others = ", ".join(f"{n} {v}" for n, v in installed.items() if n != OURS) or "none recorded"
    print(
        f"check_opencv: {len(mismatched)} file(s) of {OURS} {installed[OURS]} were overwritten by another OpenCV "
        f"wheel ({others}), e.g. {mismatched[0]}",
        file=sys.stderr,
    )
    if not args.repair:
        return 1
    version = installed[OURS]
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "-q", "--force-reinstall", "--no-deps", f"{OURS}=={version}"],
        check=True,
    )
    left = foreign_files(metadata.distribution(OURS))
    if left:
        print(f"check_opencv: still {len(left)} foreign file(s) after reinstalling {OURS}", file=sys.stderr)
        return 1
    print(f"check_opencv: reinstalled {OURS} {version}; every cv2 file is its own again")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
