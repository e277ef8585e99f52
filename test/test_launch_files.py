"""Launch files (launch is not on PyPI, so they are checked statically): they parse, and every
executable and config file they name exists in the installed package."""
import ast
import pathlib

import pytest

TOP = pathlib.Path(__file__).resolve().parent.parent
SHARE = TOP / "install" / "par4_ros" / "share" / "par4_ros"
LAUNCH_FILES = sorted((TOP / "launch").glob("*.launch.py"))


def _strings(tree):
    return {node.value for node in ast.walk(tree) if isinstance(node, ast.Constant) and isinstance(node.value, str)}


@pytest.mark.parametrize("path", LAUNCH_FILES, ids=lambda p: p.name)
def test_launch_file_names_installed_executables_and_configs(path):
    tree = ast.parse(path.read_text(), filename=str(path))
    functions = [node.name for node in tree.body if isinstance(node, ast.FunctionDef)]
    assert "generate_launch_description" in functions
    strings = _strings(tree)
    executables = {name for name in strings if "/" not in name and len(name) < 64
                   and (SHARE.parent.parent / "lib" / "par4_ros" / name).is_file()}
    assert {"kinematics", "trajectory", "can_bridge", "cycle_recorder"} <= executables
    configs = {name for name in strings if name.endswith(".yaml")}
    assert configs and all((SHARE / "config" / name).is_file() for name in configs), configs


def test_both_launch_files_exist():
    assert {p.name for p in LAUNCH_FILES} == {"par4_sim.launch.py", "par4_hw.launch.py"}
