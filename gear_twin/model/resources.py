"""Locate the package's installed share files (config) with or without an ament index."""

import os
from pathlib import Path
import sys

PACKAGE = 'gear_twin'


def share_dir():
    """
    Directory holding package.xml and config/ for this installation.

    Looks, in order, at the ament index (a colcon/ROS install), the source tree (editable
    install, tests) and the interpreter prefix (pip install). AMENT_PREFIX_PATH is unset in a
    plain venv, so the index is only consulted when it is set.
    """
    if os.environ.get('AMENT_PREFIX_PATH'):
        try:
            from ament_index_python.packages import get_package_share_directory
            return Path(get_package_share_directory(PACKAGE))
        except (ImportError, LookupError, ValueError):
            pass
    source = Path(__file__).resolve().parents[2]
    if (source / 'config').is_dir() and (source / 'package.xml').is_file():
        return source
    return Path(sys.prefix) / 'share' / PACKAGE


def config_path(name):
    """Path of a file in the package's config/ directory."""
    return share_dir() / 'config' / name


def default_gearset_path():
    """Path of the built-in default gear set (the paper's pair)."""
    return config_path('paper_gearset.yaml')
