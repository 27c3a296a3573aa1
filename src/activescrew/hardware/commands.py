"""``activescrew devices``: list the connected RealSense cameras."""

from __future__ import annotations

import argparse
import json
import sys


def configure_devices(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print the list as JSON")


def run_devices(args: argparse.Namespace) -> int:
    """Exit status 0 when at least one camera is found, 1 when none, 2 when pyrealsense2 fails."""
    from activescrew.hardware.interfaces import DeviceError
    from activescrew.hardware.realsense import list_devices

    try:
        devices = list_devices()
    except (DeviceError, RuntimeError) as exc:
        print(f"error: cannot query RealSense devices: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(devices, indent=2))
    elif not devices:
        print("no RealSense camera found (check the USB 3 cable and `lsusb | grep Intel`)")
    else:
        for d in devices:
            print(f"{d['name']}  serial {d['serial']}  firmware {d['firmware']}  USB {d['usb']}")
    return 0 if devices else 1
