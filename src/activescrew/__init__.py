"""activescrew: find every screw and nut on an EV battery pack and locate it in 3-D."""

__version__ = "0.1.0"
