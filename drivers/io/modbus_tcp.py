"""The `modbus-tcp` backend: a Modbus TCP I/O module (coils out, discrete inputs in)."""

from drivers.io.modbus import ModbusTcpBase as ModbusTcpIo

__all__ = ["ModbusTcpIo"]
