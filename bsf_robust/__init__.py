"""bsf-robust: uncertainty-aware planning of black soldier fly egg production."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("bsf-robust")
except PackageNotFoundError:  # running from a source tree without installing
    __version__ = "0.0.0+source"
