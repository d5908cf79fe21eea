"""ROS is an optional extra: only msm_plugin/ros imports rclpy or ROS messages (checked in the
source, so it holds whether or not the extra is installed here)."""
import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[2] / "msm_plugin"
ROS_MODULES = {"rclpy", "sensor_msgs", "std_msgs", "std_srvs", "visualization_msgs", "builtin_interfaces",
               "geometry_msgs", "rosidl_runtime_py", "rcl_interfaces"}


def _imported(tree: ast.AST):
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            yield from (a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            yield node.module


def test_only_the_ros_subpackage_imports_ros():
    offenders = []
    for path in PACKAGE.rglob("*.py"):
        if (PACKAGE / "ros") in path.parents:
            continue
        for name in _imported(ast.parse(path.read_text(), str(path))):
            if name.split(".")[0] in ROS_MODULES or name.startswith("msm_plugin.ros"):
                offenders.append(f"{path.relative_to(PACKAGE.parent)}: {name}")
    assert not offenders, offenders


def test_the_ros_subpackage_is_found():
    assert (PACKAGE / "ros" / "node.py").is_file()
