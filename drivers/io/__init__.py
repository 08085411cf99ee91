"""Digital I/O backends, found by name and imported only when asked for.

A missing optional dependency (pymodbus, pyserial) breaks only its own backend: the
registry maps each name to a module and class, imported on first use, as python-can does.
"""

from __future__ import annotations

import importlib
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


def make_backend(name: str, **params: Any) -> IoBackend:
    """A backend by name, configured with its own keyword parameters."""
    return backend_class(name)(**params)


__all__ = ["BACKENDS", "IoBackend", "IoState", "backend_class", "make_backend"]
