"""WorldDrive: world-model planning, served. The ``worlddrive`` command lives in :mod:`worlddrive.cli`."""

__version__ = "0.1.0"
