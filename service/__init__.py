"""kf-service: per-fiducial Kalman filtering of optical-tracker streams over Zenoh."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("kf-service")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0"

__all__ = ["__version__"]
