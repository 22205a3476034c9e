"""The ground every layer stands on: embodiments, grid codes, options, errors, locks, devices, precision and checkpoint
files, the pretrained models' resolver."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("ucap")
except PackageNotFoundError:  # running from a source tree without install
    __version__ = "0.0.0+unknown"
