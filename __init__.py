"""redundant-hil: HIL emulation of redundantly actuated, backlash-free geared machines on CAN.

The repository's top-level folders are its packages: ``redundant_hil.mechanism``, ``.protocol``,
``.drive``, ``.plant``, ``.supervisor``, ``.tools``, ``.scenarios``.
"""
from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("redundant-hil")
except PackageNotFoundError:  # run from a source tree that is not installed
    __version__ = "0+unknown"
