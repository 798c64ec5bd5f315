"""The installed package's version, for every tool's ``--version`` (blf-fleet, blf-companion, sim-plant)."""
from importlib.metadata import PackageNotFoundError, version

DISTRIBUTION = "blf-formation"


def package_version() -> str:
    """This package's version as installed (pyproject.toml's), or a note when it is not installed."""
    try:
        return version(DISTRIBUTION)
    except PackageNotFoundError:       # run from a source tree that was never installed
        return "unknown (not installed)"
