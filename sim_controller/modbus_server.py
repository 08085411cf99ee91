"""The simulated I/O module as a Modbus server: the only module that calls the pymodbus
server side (3.16, SimData/SimDevice: the datastore classes go away in pymodbus 4.0).

Coils are the module's outputs, discrete inputs its inputs, addressed bit by bit from 0
(non-shared blocks). The device's action hook runs before each request is served: it
holds a request while the module is silent, applies coil writes to the module (and so to
the controllers' go inputs), and refreshes coils and discrete inputs from the module.
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import logging

from pymodbus.framer import FramerType
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from sim_controller.iomodule import SimIoModule

logging.getLogger("pymodbus").setLevel(logging.CRITICAL)

FC_READ_COILS = 1
FC_READ_DISCRETE = 2
FC_WRITE_COIL = 5
FC_WRITE_COILS = 15


def _device(module: SimIoModule, device_id: int) -> SimDevice:
    size = max(16, (module.size + 15) // 16 * 16)

    async def action(
        fc: int,
        start: int,
        address: int,
        count: int,
        registers: list[int],
        values: list[int] | list[bool] | None,
    ) -> None:
        await module.gate()
        if fc in (FC_WRITE_COIL, FC_WRITE_COILS) and values is not None:
            module.write_outputs(address, [bool(v) for v in values])
            if module.ack_delay > 0:  # applied at once, answered late (a slow network)
                await asyncio.sleep(module.ack_delay)
        elif fc in (FC_READ_DISCRETE, FC_READ_COILS):
            # Both from the module: its outputs may change other than by a Modbus write
            # (a test, a fault), and a read answers what the module holds.
            held = module.read_inputs(0, module.size) if fc == FC_READ_DISCRETE else module.outputs
            bits = list(held) + [False] * (size - module.size)
            for r in range(size // 16):
                registers[r] = sum(1 << i for i in range(16) if bits[16 * r + i])
        return None

    bits = [SimData(0, values=[False] * size, datatype=DataType.BITS)]
    regs = [SimData(0, count=1, values=0, datatype=DataType.REGISTERS)]
    return SimDevice(id=device_id, simdata=(bits, list(bits), regs, list(regs)), action=action)


class ModbusModuleServer:
    """Serves a SimIoModule over Modbus TCP (``port``) or RTU (``serial_device``)."""

    def __init__(
        self,
        module: SimIoModule,
        *,
        host: str = "127.0.0.1",
        port: int = 0,
        serial_device: str | None = None,
        baudrate: int = 115_200,
        device_id: int = 1,
    ) -> None:
        self.module = module
        self._host, self._port = host, port
        self._serial, self._baud = serial_device, baudrate
        self._device_id = device_id
        self._server: ModbusTcpServer | ModbusSerialServer | None = None
        self._last_port = 0

    @property
    def port(self) -> int:
        assert self._server is not None
        assert self._serial is None, "a serial server has no port"
        listener = self._server.transport  # an asyncio.Server while listening
        return int(listener.sockets[0].getsockname()[1])  # type: ignore[attr-defined]

    def rebind_to_same_port(self) -> None:
        """After close(): the next start() listens where this server listened."""
        if self._serial is None and self._last_port:
            self._port = self._last_port

    async def start(self) -> None:
        device = _device(self.module, self._device_id)
        if self._serial is None:
            self._server = ModbusTcpServer(
                device, framer=FramerType.SOCKET, address=(self._host, self._port)
            )
        else:
            self._server = ModbusSerialServer(
                device, framer=FramerType.RTU, port=self._serial, baudrate=self._baud
            )
        try:
            await self._server.serve_forever(background=True)
        except RuntimeError as exc:  # pymodbus says no more than that it could not listen
            where = f"{self._host}:{self._port}" if self._serial is None else self._serial
            raise OSError(errno.EADDRINUSE, f"the I/O module cannot listen on {where}") from exc
        if self._serial is None:
            self._last_port = self.port

    def drop_connections(self) -> None:
        """Reset every client connection (the module reboots or a cable is pulled)."""
        if self._server is None:
            return
        for conn in list(self._server.active_connections.values()):
            if conn.transport is not None:
                conn.transport.abort()  # type: ignore[attr-defined]

    async def close(self) -> None:
        if self._server is not None:
            self.module.set_silent(False)  # release held requests so their tasks end
            with contextlib.suppress(Exception):
                await self._server.shutdown()  # type: ignore[no-untyped-call]  # pymodbus 3.16: unannotated
            self._server = None
            await asyncio.sleep(0)  # let the transports' close callbacks run
