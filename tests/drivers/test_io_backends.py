"""One behaviour suite over every I/O backend, each against a real peer: the simulated
module as a Modbus TCP server, as a Modbus RTU server behind a pty null modem, as a
Numato-style GPIO module on a pty, and the in-process memory module.

The memory and Modbus TCP backends run on the virtual clock (their deadlines are exact
there); the serial ones talk through ptys, whose kernel queues no virtual clock can wait
for, so each check runs again for them on real time (``*_on_a_serial_line``), with a
deadline a loaded machine keeps and no timing asserted."""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass

import pytest

from drivers.errors import IoRefused, IoTimeout, IoUnavailable, UnknownBackend
from drivers.io import backend_class, make_backend
from drivers.io.base import IoBackend, IoState
from drivers.io.memory import MemoryModule
from sim_controller.gpio_server import GpioModuleServer
from sim_controller.iomodule import SimIoModule
from sim_controller.modbus_server import ModbusModuleServer
from sim_controller.ptys import NullModem
from tests.support import on_virtual_clock

KINDS = ["memory", "modbus-tcp", "modbus-rtu", "serial-gpio"]
SERIAL = ["modbus-rtu", "serial-gpio"]  # behind ptys: real time
VIRTUAL = [k for k in KINDS if k not in SERIAL]
DEADLINE = 0.2
SERIAL_DEADLINE = 5.0  # s: a pty on a loaded machine, real time


@dataclass
class Rig:
    kind: str
    module: SimIoModule
    io: IoBackend
    server: ModbusModuleServer | GpioModuleServer | None

    def drop(self) -> None:
        assert isinstance(self.server, ModbusModuleServer)
        self.server.drop_connections()


@contextlib.asynccontextmanager
async def _rig(kind: str) -> AsyncIterator[Rig]:
    module = SimIoModule(size=16)
    server: ModbusModuleServer | GpioModuleServer | None = None
    modem = None
    if kind == "modbus-tcp":
        server = ModbusModuleServer(module)
        await server.start()
        io = make_backend(kind, host="127.0.0.1", port=server.port)
    elif kind == "modbus-rtu":
        modem = NullModem()
        server = ModbusModuleServer(module, serial_device=modem.a.path)
        await server.start()
        io = make_backend(kind, device=modem.b.path)
    elif kind == "serial-gpio":
        server = GpioModuleServer(module, pins=8)
        await server.start()
        io = make_backend(kind, device=server.device, outputs=[0, 1, 2, 3])
    else:
        mem = MemoryModule.named("suite", 16)
        mem.inputs = module.inputs
        mem.watch_outputs(lambda n, v: module.write_outputs(n, [v]))
        io = make_backend(kind, module="suite")
    await io.open()
    try:
        yield Rig(kind, module, io, server)
    finally:
        await io.close()
        if server is not None:
            await server.close()
        if modem is not None:
            modem.close()
        MemoryModule.forget("suite")


@pytest.fixture(params=VIRTUAL)
async def rig(request: pytest.FixtureRequest) -> AsyncIterator[Rig]:
    async with _rig(request.param) as made:
        yield made


async def test_a_group_of_outputs_is_written_in_one_request(rig: Rig) -> None:
    before = rig.module.writes
    await rig.io.write_outputs(1, [True, False, True], deadline(rig))
    assert rig.module.outputs[:5] == [False, True, False, True, False]
    if rig.kind != "memory":  # the memory backend applies each output through a watcher
        assert rig.module.writes == before + 1
    await rig.io.write_outputs(1, [False, False, False], deadline(rig))
    assert rig.module.outputs[:5] == [False] * 5


async def test_outputs_read_back_as_the_module_holds_them(rig: Rig) -> None:
    await rig.io.write_outputs(1, [True, False, True], deadline(rig))
    assert await rig.io.read_outputs(0, 4, deadline(rig)) == (False, True, False, True)
    await rig.io.write_outputs(2, [True], deadline(rig))
    assert await rig.io.read_outputs(2, 2, deadline(rig)) == (True, True)


async def test_inputs_are_read_as_the_module_sees_them(rig: Rig) -> None:
    rig.module.inputs[5] = True
    rig.module.inputs[6] = False
    rig.module.inputs[7] = True
    assert await rig.io.read_inputs(5, 3, deadline(rig)) == (True, False, True)
    rig.module.inputs[6] = True
    assert await rig.io.read_inputs(6, 1, deadline(rig)) == (True,)


async def test_lines_outside_the_module_are_refused(rig: Rig) -> None:
    with pytest.raises(IoRefused):
        await rig.io.read_inputs(60, 2, deadline(rig))


@pytest.mark.parametrize("rig", ["modbus-tcp"], indirect=True)
async def test_a_silent_module_times_out_within_the_deadline(rig: Rig) -> None:
    rig.module.set_silent(True)
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    with pytest.raises(IoTimeout, match="no answer"):
        await rig.io.read_inputs(0, 2, DEADLINE)
    if on_virtual_clock():  # our deadline, not pymodbus' own 3 s (times its retries)
        assert loop.time() - t0 == pytest.approx(DEADLINE, abs=1e-9)
    assert rig.io.state is IoState.DOWN


@pytest.mark.parametrize("rig", ["modbus-tcp"], indirect=True)
async def test_a_late_answer_is_never_taken_for_a_newer_request(rig: Rig) -> None:
    rig.module.inputs[0] = True
    rig.module.set_silent(True)
    with pytest.raises(IoTimeout):
        await rig.io.read_inputs(0, 1, DEADLINE)
    rig.module.inputs[0] = False
    rig.module.set_silent(False)  # the held request is answered now, to a dropped link
    assert await rig.io.read_inputs(0, 1, deadline(rig)) == (False,)


@pytest.mark.parametrize("rig", ["modbus-tcp"], indirect=True)
async def test_a_write_that_timed_out_is_never_sent_again(rig: Rig) -> None:
    rig.module.set_silent(True)
    with pytest.raises(IoTimeout):
        await rig.io.write_outputs(0, [True, True], DEADLINE)
    rig.module.set_silent(False)
    await rig.io.read_inputs(0, 1, deadline(rig))  # a later request: the link works again
    assert rig.module.writes <= 1  # applied once, late, or not at all; never twice


@pytest.mark.parametrize("rig", ["modbus-tcp"], indirect=True)
async def test_after_the_module_drops_the_link_the_backend_reconnects(rig: Rig) -> None:
    rig.module.inputs[3] = True
    rig.drop()
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    try:
        got = await rig.io.read_inputs(3, 1, 10.0)
    except IoUnavailable:  # the request was in flight when the link went: it fails at once,
        assert loop.time() - t0 < 0.01  # not at its deadline (a round trip, virtual clock)
        got = await rig.io.read_inputs(3, 1, 1.0)
    assert got == (True,)


async def test_a_dead_module_fails_fast_with_bounded_reconnect_attempts() -> None:
    server = ModbusModuleServer(SimIoModule())
    await server.start()
    port = server.port
    await server.close()  # nothing listens there now
    io = make_backend("modbus-tcp", host="127.0.0.1", port=port)
    with pytest.raises(IoUnavailable, match="cannot connect"):
        await io.open()
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    for _ in range(200):
        with pytest.raises(IoUnavailable):
            await io.read_inputs(0, 1, DEADLINE)
    # no call waited: backoff answers at once (200 waits of the deadline would take 40 s)
    assert loop.time() - t0 < 0.01  # virtual clock: a refused connect or two, no waits
    assert io.reconnects <= 2  # and nothing hammers the network meanwhile
    await io.close()


def test_the_registry_names_every_backend_and_refuses_unknown_ones() -> None:
    assert {backend_class(k).name for k in KINDS} == set(KINDS)
    with pytest.raises(UnknownBackend, match="no such I/O backend"):
        backend_class("profibus")


@pytest.mark.realtime  # a pty
async def test_gpio_without_readall_serves_single_pins_only() -> None:
    module = SimIoModule()
    server = GpioModuleServer(module, pins=8, has_all=False)
    await server.start()
    io = make_backend("serial-gpio", device=server.device, has_all=False)
    await io.open()
    await io.write_outputs(2, [True], SERIAL_DEADLINE)
    module.inputs[4] = True
    assert await io.read_inputs(4, 1, SERIAL_DEADLINE) == (True,)
    assert module.outputs[2] is True
    with pytest.raises(IoRefused, match="readall/writeall"):
        await io.write_outputs(0, [True, True], SERIAL_DEADLINE)
    await io.close()
    await server.close()


async def test_a_cancelled_read_is_cancelled_even_as_its_answer_arrives(rig: Rig) -> None:
    """A request cancelled at any instant ends cancelled, never with a value: on Python
    3.11 the Modbus client's wait_for swallows a cancellation that lands as the answer
    arrives (gh-86296), and the backend delivers it. Cancelled after 0..40 loop turns,
    so some land on that instant."""
    from tests.support import swallowed_cancellations

    swallowed = await swallowed_cancellations(
        lambda: rig.io.read_inputs(0, 4, deadline(rig)), tries=300, seed=7, turns=40
    )
    assert swallowed == 0
    assert len(await rig.io.read_inputs(0, 4, deadline(rig))) == 4  # and the backend still works


# ---------------------------------------------------------------- the serial lines


@pytest.fixture(params=SERIAL)
async def serial_rig(request: pytest.FixtureRequest) -> AsyncIterator[Rig]:
    async with _rig(request.param) as made:
        yield made


def deadline(rig: Rig) -> float:
    """The deadline of a request that must be answered: on a pty, on real time, one that a
    loaded machine keeps (a request that must time out keeps DEADLINE everywhere)."""
    return DEADLINE if rig.kind not in SERIAL else SERIAL_DEADLINE


def on_serial_lines(check: Callable[[Rig], Awaitable[None]]) -> Callable[[Rig], Awaitable[None]]:
    """``check`` again, on each serial backend on real time."""

    @pytest.mark.realtime
    async def test(serial_rig: Rig) -> None:
        await check(serial_rig)

    test.__name__ = f"{check.__name__}_on_a_serial_line"
    test.__doc__ = check.__doc__
    return test


test_a_group_of_outputs_is_written_in_one_request_on_a_serial_line = on_serial_lines(
    test_a_group_of_outputs_is_written_in_one_request
)
test_outputs_read_back_as_the_module_holds_them_on_a_serial_line = on_serial_lines(
    test_outputs_read_back_as_the_module_holds_them
)
test_inputs_are_read_as_the_module_sees_them_on_a_serial_line = on_serial_lines(
    test_inputs_are_read_as_the_module_sees_them
)
test_lines_outside_the_module_are_refused_on_a_serial_line = on_serial_lines(
    test_lines_outside_the_module_are_refused
)
test_a_silent_module_times_out_within_the_deadline_on_a_serial_line = on_serial_lines(
    test_a_silent_module_times_out_within_the_deadline
)
test_a_late_answer_is_never_taken_for_a_newer_request_on_a_serial_line = on_serial_lines(
    test_a_late_answer_is_never_taken_for_a_newer_request
)
test_a_write_that_timed_out_is_never_sent_again_on_a_serial_line = on_serial_lines(
    test_a_write_that_timed_out_is_never_sent_again
)
test_a_cancelled_read_is_cancelled_even_as_its_answer_arrives_on_a_serial_line = on_serial_lines(
    test_a_cancelled_read_is_cancelled_even_as_its_answer_arrives
)
