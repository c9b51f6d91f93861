"""redundant-hil: HIL emulation of redundantly actuated, backlash-free geared machines on CAN.

The repository's top-level folders are its packages: ``redundant_hil.mechanism``, ``.protocol``,
``.drive``, ``.plant``, ``.supervisor``, ``.tools``, ``.scenarios``.
"""


def __getattr__(name: str):
    # ``__version__`` on first use: importlib.metadata costs tens of milliseconds, and every
    # `hil` command imports this package (`hil --help` should not pay for it).
    if name != "__version__":
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    from importlib.metadata import PackageNotFoundError, version

    try:
        value = version("redundant-hil")
    except PackageNotFoundError:  # run from a source tree that is not installed
        value = "0+unknown"
    globals()["__version__"] = value
    return value
