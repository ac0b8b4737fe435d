"""Our hardware drivers against the real vendor libraries (the `robot` and `pi` extras, in dev):
every call the UR5 backend makes must bind to ur_rtde's pybind11 signatures, a robot that is not
there must fail in one line within the connect timeout, and the HX711 source must read through
JoyIT-hx711py and gpiozero (on gpiozero's mock pins: there is no GPIO here).

The fakes in `fake_rtde.py` stand in for the robot in the other tests; this file is what keeps
them honest."""

from __future__ import annotations

import re
import time
from typing import Any

import pytest

rtde_control = pytest.importorskip("rtde_control", reason="the robot extra: pip install -e '.[robot]'")
import rtde_receive  # noqa: E402

from ninja_cli.errors import NinjaError  # noqa: E402
from ninja_cli.hardware.sources import HX711Source, SourceError  # noqa: E402
from ninja_cli.hardware.ur5.backend import RTDEBackend  # noqa: E402

_SIGNATURE = re.compile(r"^\s*(?:\d+\.\s*)?(\w+)\(self: [\w.]+(.*?)\)\s*->", re.M)


def _overloads(cls: type, name: str) -> list[list[tuple[str, bool]]]:
    """Each pybind11 overload of `cls.name` as [(parameter, has_default)], from its docstring."""
    doc = getattr(cls, name).__doc__ or ""
    found = []
    for match in _SIGNATURE.finditer(doc):
        if match.group(1) != name and name != "__init__":
            continue
        rest = match.group(2).lstrip(", ")
        params = [p.strip() for p in re.split(r",\s*(?![^\[]*\])", rest) if p.strip()]
        found.append([(p.split(":")[0].strip(), "=" in p) for p in params])
    assert found, f"{cls.__name__}.{name}: no signature in its docstring"
    return found


def _binds(params: list[tuple[str, bool]], args: tuple, kwargs: dict[str, Any]) -> bool:
    names = [p for p, _ in params]
    required = sum(1 for _, has_default in params if not has_default)
    if len(args) > len(params) or any(k not in names[len(args) :] for k in kwargs):
        return False
    return len(args) + sum(1 for k in kwargs if names.index(k) < required) >= required


class _Recorder:
    """Stands in for an RTDE interface: records (method, args, kwargs) and returns a dummy."""

    def __init__(self, calls: list, interface: type) -> None:
        self._calls, self._interface = calls, interface

    def __getattr__(self, name: str):
        def call(*args: Any, **kwargs: Any) -> Any:
            self._calls.append((self._interface, name, args, kwargs))
            return [0.0] * 6 if name.startswith("get") else True

        return call


def test_every_call_the_backend_makes_binds_to_ur_rtde() -> None:
    calls: list = []
    backend = RTDEBackend.__new__(RTDEBackend)
    backend.control = _Recorder(calls, rtde_control.RTDEControlInterface)
    backend.receive = _Recorder(calls, rtde_receive.RTDEReceiveInterface)
    backend.servoL([0.1] * 6, 0.25, 0.5, 0.002, 0.1, 300)
    backend.servoStop()
    backend.stopScript()
    backend.getActualTCPPose()
    backend.setTcp([0.0] * 6)
    backend.setPayload(0.3, [0.0, 0.0, 0.05])
    backend.waitPeriod(backend.initPeriod())
    backend.disconnect()
    made = {name for _, name, _, _ in calls}
    assert made >= {"servoL", "servoStop", "stopScript", "disconnect", "getActualTCPPose", "setTcp"}
    for interface, name, args, kwargs in calls:
        assert hasattr(interface, name), f"ur_rtde's {interface.__name__} has no {name}"
        assert any(_binds(o, args, kwargs) for o in _overloads(interface, name)), (
            f"{interface.__name__}.{name}{args} does not fit {_overloads(interface, name)}"
        )


def test_the_constructors_take_what_the_backend_passes() -> None:
    for interface in (rtde_control.RTDEControlInterface, rtde_receive.RTDEReceiveInterface):
        overloads = _overloads(interface, "__init__")
        assert any(_binds(o, ("192.168.1.10", 500.0), {}) for o in overloads), overloads
        assert any(o and o[0][0] == "hostname" for o in overloads)


def test_no_robot_is_one_line_within_the_connect_timeout(capfd) -> None:
    t0 = time.monotonic()
    with pytest.raises(NinjaError) as raised:
        RTDEBackend("127.0.0.1", connect_timeout_s=3.0)  # nothing listens on the RTDE port here
    assert time.monotonic() - t0 < 3.0 + 1.0
    message = str(raised.value)
    assert "\n" not in message and "cannot connect to the UR robot at 127.0.0.1" in message


def test_the_hx711_source_reads_through_the_real_library_on_mock_pins() -> None:
    gpiozero = pytest.importorskip("gpiozero", reason="the pi extra: pip install -e '.[pi]'")
    from gpiozero.pins.mock import MockFactory

    previous = gpiozero.Device.pin_factory
    gpiozero.Device.pin_factory = MockFactory()
    try:
        source = HX711Source(data_pin=23, clock_pin=24, ready_timeout_s=0.05)
        assert source.read() == 0  # DOUT held low: ready, and 24 zero bits are the code 0
        gpiozero.Device.pin_factory.pin(23).drive_high()
        assert source.read() is None  # DOUT high: the HX711 is not ready within the timeout
        source.close()
    finally:
        gpiozero.Device.pin_factory.close()
        gpiozero.Device.pin_factory = previous


def test_the_hx711_source_without_gpio_is_one_line() -> None:
    pytest.importorskip("gpiozero", reason="the pi extra: pip install -e '.[pi]'")
    with pytest.raises(SourceError) as raised:
        HX711Source(data_pin=23, clock_pin=24)  # no Raspberry Pi here: no pin factory
    assert "\n" not in str(raised.value) and "GPIO 23" in str(raised.value)
