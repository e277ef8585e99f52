"""Every par4_msgs interface imports, survives CDR serialisation, and works through real rclpy."""
import importlib
import math
import pathlib

import pytest
import rclpy
from rclpy.serialization import deserialize_message, serialize_message

from helpers import wait_for

SPEC = pathlib.Path(__file__).resolve().parent.parent / "par4_msgs_spec"
MESSAGES = sorted(p.stem for p in (SPEC / "msg").glob("*.msg"))
SERVICES = sorted(p.stem for p in (SPEC / "srv").glob("*.srv"))
ACTIONS = sorted(p.stem for p in (SPEC / "action").glob("*.action"))


def _type(kind, name):
    return getattr(importlib.import_module(f"par4_msgs.{kind}"), name)


def _fill(message, seed=1.0):
    """Give every field of a message a non-default value, recursively, so a round trip can fail."""
    for field, kind in message.get_fields_and_field_types().items():
        value = getattr(message, field)
        if kind == "string":
            setattr(message, field, f"{field}-{seed}")
        elif kind == "boolean":
            setattr(message, field, True)
        elif kind in ("double", "float"):
            setattr(message, field, seed + 0.25)
        elif kind.startswith(("int", "uint", "octet")):
            setattr(message, field, 7)
        elif kind.startswith(("double[", "float[")) and "]" in kind and not kind.endswith("[]"):
            setattr(message, field, [seed + k for k in range(len(value))])
        elif kind.startswith("sequence<double") or kind.startswith("sequence<float"):
            setattr(message, field, [seed, -seed, math.pi])
        elif kind.startswith("sequence<int") or kind.startswith("sequence<uint"):
            setattr(message, field, [1, -1] if kind.startswith("sequence<int") else [1, 2])
        elif kind.startswith("sequence<string"):
            setattr(message, field, ["a", "b"])
        elif kind.startswith("sequence<"):
            setattr(message, field, [_fill(_element_type(kind)(), seed + 1)])
        elif hasattr(value, "get_fields_and_field_types"):
            _fill(value, seed + 1)
    return message


def _element_type(kind):
    # "sequence<geometry_msgs/PoseStamped>" or, bounded, "sequence<geometry_msgs/PoseStamped, 10000>"
    package, _, name = kind[len("sequence<"):-1].split(",")[0].strip().partition("/")
    return getattr(importlib.import_module(f"{package}.msg"), name)


def _all_types():
    for name in MESSAGES:
        yield f"msg/{name}", _type("msg", name)
    for name in SERVICES:
        service = _type("srv", name)
        yield f"srv/{name}.Request", service.Request
        yield f"srv/{name}.Response", service.Response
    for name in ACTIONS:
        action = _type("action", name)
        for part in ("Goal", "Result", "Feedback"):
            yield f"action/{name}.{part}", getattr(action, part)


@pytest.mark.parametrize("label,message_type", list(_all_types()), ids=lambda v: v if isinstance(v, str) else "")
def test_round_trip_through_cdr(label, message_type):
    original = _fill(message_type())
    assert original != message_type(), f"{label}: filling changed nothing"
    restored = deserialize_message(serialize_message(original), message_type)
    assert restored == original


def test_every_interface_file_is_built():
    assert MESSAGES and SERVICES and ACTIONS
    cmake = (SPEC / "CMakeLists.txt").read_text()
    for kind, names in (("msg", MESSAGES), ("srv", SERVICES), ("action", ACTIONS)):
        for name in names:
            assert f'"{kind}/{name}.{kind}"' in cmake, name


@pytest.mark.parametrize("name", SERVICES)
def test_a_service_of_each_type_answers_in_process(executor, name):
    service_type = _type("srv", name)
    server_node = rclpy.create_node(f"server_{name.lower()}")
    client_node = rclpy.create_node(f"client_{name.lower()}")
    seen = []

    def answer(request, response):
        seen.append(request)
        _fill(response, seed=3.0)
        return response

    server_node.create_service(service_type, f"probe_{name.lower()}", answer)
    client = client_node.create_client(service_type, f"probe_{name.lower()}")
    executor.add_node(server_node)
    executor.add_node(client_node)
    assert client.wait_for_service(timeout_sec=5.0)
    request = _fill(service_type.Request(), seed=2.0)
    response = wait_for(client.call_async(request), timeout=5.0)
    assert seen == [request]
    assert response == _fill(service_type.Response(), seed=3.0)
