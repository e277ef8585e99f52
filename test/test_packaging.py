"""The installed layout is what `ros2 run`, `ros2 launch` and the ament index expect."""
import ast
import os
import pathlib
import subprocess

import pytest
from catkin_pkg.package import parse_package

from par4_ros.codes import Code
from par4_ros.config import config_dir

TOP = pathlib.Path(__file__).resolve().parent.parent
INSTALL = TOP / "install" / "par4_ros"


def _console_scripts():
    tree = ast.parse((TOP / "setup.py").read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Dict):
            for key, value in zip(node.keys, node.values):
                if isinstance(key, ast.Constant) and key.value == "console_scripts":
                    return [ast.literal_eval(item).split("=")[0].strip() for item in value.elts]
    raise AssertionError("setup.py declares no console_scripts")


def test_package_manifests_are_valid_format_3():
    for path, build_type in ((TOP / "package.xml", "ament_python"),
                             (TOP / "par4_msgs_spec" / "package.xml", "ament_cmake")):
        package = parse_package(str(path))  # catkin_pkg validates strictly
        assert package.package_format == 3
        assert package.get_build_type() == build_type
    msgs = parse_package(str(TOP / "par4_msgs_spec" / "package.xml"))
    assert msgs.name == "par4_msgs"
    assert "rosidl_interface_packages" in [group.name for group in msgs.member_of_groups]
    ros = parse_package(str(TOP / "package.xml"))
    assert "par4_msgs" in [dep.name for dep in ros.exec_depends]


def test_ament_index_marks_both_packages():
    for package in ("par4_ros", "par4_msgs"):
        marker = TOP / "install" / package / "share" / "ament_index" / "resource_index" / "packages" / package
        assert marker.exists(), marker


@pytest.mark.parametrize("name", _console_scripts())
def test_every_entry_point_is_an_executable_where_ros2_run_looks(name):
    executable = INSTALL / "lib" / "par4_ros" / name
    assert executable.is_file() and os.access(executable, os.X_OK), executable


def test_manifest_and_config_are_installed_under_share():
    share = INSTALL / "share" / "par4_ros"
    assert (share / "package.xml").read_text() == (TOP / "package.xml").read_text()
    sources = sorted(p.name for p in (TOP / "config").glob("*.yaml"))
    assert sources and sorted(p.name for p in (share / "config").glob("*.yaml")) == sources
    launch_sources = sorted(p.name for p in (TOP / "launch").glob("*.launch.py"))
    assert sorted(p.name for p in (share / "launch").glob("*.launch.py")) == launch_sources


def test_config_is_found_through_the_ament_index_when_installed():
    assert config_dir() == INSTALL / "share" / "par4_ros" / "config"


def test_config_falls_back_to_the_source_tree(monkeypatch):
    monkeypatch.setenv("AMENT_PREFIX_PATH", "/nonexistent")
    assert config_dir() == TOP / "config"


def test_core_codes_equal_the_error_code_message():
    from par4_msgs.msg import ErrorCode

    for code in Code:
        assert getattr(ErrorCode, code.name) == code.value, code.name


def test_setup_rerun_changes_nothing():
    def snapshot():
        return {str(p): p.lstat().st_mtime_ns for p in (TOP / "install").rglob("*")}

    before = snapshot()
    result = subprocess.run(["bash", str(TOP / "tools" / "setup.sh")], capture_output=True, text=True,
                            timeout=120, check=True)
    assert "installing" not in result.stdout and "colcon build" not in result.stdout, result.stdout
    assert "setup: ready" in result.stdout
    assert snapshot() == before
