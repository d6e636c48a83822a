"""Where ROS 1's Python packages come from: Debian's `python3-rospy` & co. in /usr/lib/python3/dist-packages.

The project's virtualenv does not see the system's site-packages, so `import_ros()` appends that
one directory to `sys.path`, and only when a ROS command starts (`drive`, `sim-ros`), never at
package import: the system's NumPy or PyYAML must not shadow the venv's in any other command
(appended, not prepended, so the venv's copies still win).
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from halo_jax.errors import InputError

__all__ = ["ROS_DIST_PACKAGES", "ros_missing", "import_ros"]

#: Debian's directory of system Python packages (rospy, rosbag, the message packages).
ROS_DIST_PACKAGES = "/usr/lib/python3/dist-packages"
_ROS_MODULES = ("rospy", "sensor_msgs", "geometry_msgs", "nav_msgs", "std_msgs", "rosgraph_msgs")


def ros_missing() -> str | None:
    """None when ROS 1 can be used here, else why not (one line; `make ros-deps` installs it)."""
    if not (Path(ROS_DIST_PACKAGES) / "rospy").is_dir():
        return f"ROS 1 is not installed (no rospy in {ROS_DIST_PACKAGES}; run `make ros-deps`)"
    for tool in ("roscore", "rosbag"):
        if shutil.which(tool) is None:
            return f"ROS 1 is not installed ({tool} not on PATH; run `make ros-deps`)"
    return None


def import_ros():
    """Import and return `rospy` with Debian's dist-packages on the path (InputError if absent)."""
    why = ros_missing()
    if why is not None:
        raise InputError(why)
    if ROS_DIST_PACKAGES not in sys.path:
        sys.path.append(ROS_DIST_PACKAGES)
    try:
        import rospy  # noqa: F401
        for name in _ROS_MODULES[1:]:
            __import__(f"{name}.msg")
    except ImportError as err:
        raise InputError(f"ROS 1 Python packages unusable ({err}; run `make ros-deps`)") from None
    return rospy
