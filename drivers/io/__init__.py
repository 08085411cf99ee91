"""Digital I/O backends, found by name and imported only when asked for.

A missing optional dependency (pymodbus, pyserial) breaks only its own backend: the
registry maps each name to a module and class, imported on first use, as python-can does.
"""

from __future__ import annotations

import importlib
import inspect
import typing
from dataclasses import dataclass
from typing import Any

from drivers.errors import UnknownBackend
from drivers.io.base import IoBackend, IoState

BACKENDS: dict[str, tuple[str, str]] = {
    "memory": ("drivers.io.memory", "MemoryIo"),
    "modbus-tcp": ("drivers.io.modbus_tcp", "ModbusTcpIo"),
    "modbus-rtu": ("drivers.io.modbus_rtu", "ModbusRtuIo"),
    "serial-gpio": ("drivers.io.serial_gpio", "SerialGpioIo"),
}


def backend_class(name: str) -> type[IoBackend]:
    try:
        module_name, class_name = BACKENDS[name]
    except KeyError:
        raise UnknownBackend(name, f"no such I/O backend (known: {', '.join(BACKENDS)})") from None
    try:
        module = importlib.import_module(module_name)
    except ImportError as exc:
        raise UnknownBackend(name, f"its dependency is missing: {exc}") from exc
    cls: type[IoBackend] = getattr(module, class_name)
    return cls


@dataclass(frozen=True)
class Param:
    """One keyword a backend's constructor takes from a cell file."""

    name: str
    kind: type  # str, int, float or bool
    required: bool  # no default in the constructor


# What a cell file may set: plain values. A parameter of another type (serial-gpio's
# ``outputs``) is not the integrator's to set: the gateway derives it from the wiring.
_PLAIN = (str, int, float, bool)


def backend_params(name: str) -> dict[str, Param]:
    """The parameters a cell file may give backend ``name``: read from its constructor,
    the one list there is (imports the backend, as opening it would)."""
    cls = backend_class(name)
    hints = typing.get_type_hints(cls.__init__)
    out = {}
    for p in list(inspect.signature(cls.__init__).parameters.values())[1:]:
        kind = hints.get(p.name)
        if kind in _PLAIN:
            out[p.name] = Param(p.name, kind, p.default is inspect.Parameter.empty)
    return out


def make_backend(name: str, **params: Any) -> IoBackend:
    """A backend by name, configured with its own keyword parameters."""
    return backend_class(name)(**params)


__all__ = [
    "BACKENDS",
    "IoBackend",
    "IoState",
    "Param",
    "backend_class",
    "backend_params",
    "make_backend",
]
