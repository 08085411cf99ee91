"""The `modbus-rtu` backend: a Modbus RTU I/O module on a serial line."""

from drivers.io.modbus import ModbusRtuBase as ModbusRtuIo

__all__ = ["ModbusRtuIo"]
