"""The real server process (``python -m rt_controller.ads.server --create-image``) against
pyads over TCP: device services, values by name and handle, sum commands, browsing,
notifications, block reads of the rings, error codes, concurrent clients, corrupt streams and
two emulators on 127.0.0.2 / 127.0.0.3.

pyads allows one route per NetId per process and shares one TCP connection per host:port, so
the server gets a NetId of its own and one module-scoped Connection serves all tests.
The test process attaches the server's image to play the controller (status, sample ring).
"""

from __future__ import annotations

import ctypes
import itertools
import socket
import struct
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pyads
import pytest
from ads_server_helpers import ROOT, ServerProcess, free_port, start_server

from rt_controller.ads.constants import AdsErrorCode
from rt_controller.image import ProcessImage
from shared.ads_contract import (
    COMMAND_DTYPE,
    IMAGE_SIZE,
    INDEXGROUP_DATA,
    SAMPLE_DTYPE,
    STATUS_DTYPE,
    SYMBOLS,
    TwinState,
    symbol,
)

pytestmark = pytest.mark.e2e  # starts processes (rt-controller, twin-server)

NET_ID = "10.51.0.1.1.1"
E = AdsErrorCode
COMMANDS = symbol("GVL_Twin.aCommands")
SAMPLES = symbol("GVL_Twin.aSamples")


@pytest.fixture(scope="module")
def server() -> Iterator[ServerProcess]:
    proc = start_server(net_id=NET_ID)
    yield proc
    assert proc.stop() == 0  # SIGTERM: clean shutdown


@pytest.fixture(scope="module")
def plc(server: ServerProcess) -> Iterator[pyads.Connection]:
    connection = pyads.Connection(NET_ID, pyads.PORT_TC3PLC1, server.address)
    connection.open()
    connection.set_timeout(3000)
    yield connection
    connection.close()


@pytest.fixture(scope="module")
def controller(server: ServerProcess) -> Iterator[ProcessImage]:
    """The server's process image, attached here to play the 2 ms loop."""
    image = ProcessImage.attach(server.image_name)
    yield image
    image.close()


def publish(controller: ProcessImage, **fields: Any) -> None:
    status = np.zeros((), STATUS_DTYPE)
    for name, value in fields.items():
        status[name] = value
    controller.publish_status(status.tobytes())


def wait_for(predicate: Callable[[], bool], timeout_s: float = 3.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


def drain_notifications(plc: pyads.Connection) -> None:
    """Return once the server has run two more notifier cycles and everything it sent until
    then has been delivered: a sentinel on-change notification sees two writes of its own
    arrive (samples reach the client in order, on one connection). Instead of a sleep before
    checking that nothing more arrives."""
    seen: list[int] = []

    @plc.notification(pyads.PLCTYPE_ULINT)
    def sentinel(handle: int, name: str, timestamp: Any, value: int) -> None:
        seen.append(value)

    name = "GVL_Twin.nSampleReadIndex"
    start = plc.read_by_name(name, pyads.PLCTYPE_ULINT)
    attr = pyads.NotificationAttrib(8, pyads.ADSTRANS_SERVERONCHA, max_delay=0, cycle_time=1)
    handles = plc.add_device_notification(name, attr, sentinel)
    assert handles is not None
    try:
        assert wait_for(lambda: seen[:1] == [start])
        for mark in (start + 1, start + 2):
            plc.write_by_name(name, mark, pyads.PLCTYPE_ULINT)
            assert wait_for(lambda m=mark: seen[-1:] == [m])  # type: ignore[misc]
    finally:
        plc.del_device_notification(*handles)
        plc.write_by_name(name, start, pyads.PLCTYPE_ULINT)


def ads_error(fn: Callable[[], object]) -> int:
    with pytest.raises(pyads.ADSError) as info:
        fn()
    return int(info.value.err_code)


# =============================================================================================
# Device services and values
# =============================================================================================


def test_device_info_and_state(plc: pyads.Connection) -> None:
    name, version = plc.read_device_info()
    assert name == "contour-twin rt"
    assert (version.version, version.revision) == (0, 1)
    assert plc.read_state() == (pyads.ADSSTATE_RUN, 0)


def test_write_control_is_reported_by_read_state(plc: pyads.Connection) -> None:
    plc.write_control(pyads.ADSSTATE_STOP, 0, 0, pyads.PLCTYPE_INT)
    assert plc.read_state()[0] == pyads.ADSSTATE_STOP
    plc.write_control(pyads.ADSSTATE_RUN, 0, 0, pyads.PLCTYPE_INT)
    assert plc.read_state()[0] == pyads.ADSSTATE_RUN


def test_read_write_by_name(plc: pyads.Connection) -> None:
    plc.write_by_name("GVL_Twin.stParams.fKce", 0.625, pyads.PLCTYPE_LREAL)
    assert plc.read_by_name("GVL_Twin.stParams.fKce", pyads.PLCTYPE_LREAL) == 0.625
    plc.write_by_name("GVL_Twin.nCmdWriteIndex", 2**40 + 3, pyads.PLCTYPE_ULINT)
    assert plc.read_by_name("GVL_Twin.nCmdWriteIndex", pyads.PLCTYPE_ULINT) == 2**40 + 3
    plc.write_by_name("GVL_Twin.stParams.fDuMax[2]", 1.5e-5, pyads.PLCTYPE_LREAL)
    assert plc.read_by_name("GVL_Twin.stParams.fDuMax") == [0.0, 0.0, 1.5e-5, 0.0, 0.0]
    plc.write_by_name("gvl_twin.stcontrol.nsequence", 12, pyads.PLCTYPE_UDINT)
    assert plc.read_by_name("GVL_Twin.stControl.nSequence") == 12  # type via 0xF009
    plc.write_by_name("GVL_Twin.stParams.bFeedback", True, pyads.PLCTYPE_BOOL)
    assert plc.read_by_name("GVL_Twin.stParams.bFeedback") is True


def test_controller_values_are_read_consistently(
    plc: pyads.Connection, controller: ProcessImage
) -> None:
    publish(controller, nCycle=123, fTtpError=1.5e-6, eState=TwinState.RUNNING, sLastError=b"none")
    assert plc.read_by_name("GVL_Twin.stStatus.nCycle", pyads.PLCTYPE_ULINT) == 123
    assert plc.read_by_name("GVL_Twin.stStatus.fTtpError") == 1.5e-6
    assert plc.read_by_name("GVL_Twin.stStatus.eState") == TwinState.RUNNING
    assert plc.read_by_name("GVL_Twin.stStatus.sLastError", pyads.PLCTYPE_STRING) == "none"


def test_handles(plc: pyads.Connection) -> None:
    handle = plc.get_handle("GVL_Twin.nSampleReadIndex")
    assert handle
    plc.write_by_name("", 77, pyads.PLCTYPE_ULINT, handle=handle)
    assert plc.read_by_name("", pyads.PLCTYPE_ULINT, handle=handle) == 77
    plc.release_handle(handle)
    assert ads_error(lambda: plc.read_by_name("", pyads.PLCTYPE_ULINT, handle=handle)) == (
        E.SYMBOL_NOT_FOUND
    )


def test_sum_read_and_write(plc: pyads.Connection) -> None:
    values = {
        "GVL_Twin.nHeartbeat": 4,
        "GVL_Twin.stControl.nCommand": 1,
        "GVL_Twin.stParams.fWatchdog_s": 0.5,
        "GVL_Twin.nSampleReadIndex": 9,
    }
    errors = plc.write_list_by_name(values)
    assert set(errors.values()) == {"no error"}
    assert plc.read_list_by_name(list(values)) == values
    mixed = plc.write_list_by_name({"GVL_Twin.nHeartbeat": 5, "GVL_Twin.nCmdReadIndex": 1})
    assert mixed["GVL_Twin.nHeartbeat"] == "no error"
    assert mixed["GVL_Twin.nCmdReadIndex"] != "no error"  # controller-owned: refused
    assert plc.read_list_by_name(["GVL_Twin.nHeartbeat", "GVL_Twin.nCmdReadIndex"]) == {
        "GVL_Twin.nHeartbeat": 5,
        "GVL_Twin.nCmdReadIndex": 0,
    }


def test_get_all_symbols_and_symbol_info(plc: pyads.Connection) -> None:
    symbols = plc.get_all_symbols()
    assert [s.name for s in symbols] == [s.name for s in SYMBOLS]
    by_name = {s.name: s for s in symbols}
    for s in SYMBOLS:
        assert by_name[s.name].index_group == INDEXGROUP_DATA
        assert by_name[s.name].index_offset == s.offset
        assert by_name[s.name].symbol_type == s.type_name
    act = plc.get_symbol("GVL_Twin.stStatus.fAxisAct")
    assert (act.index_offset, act.symbol_type) == (80, "ARRAY [0..4] OF LREAL")
    assert len(act.read()) == 5
    heartbeat = plc.get_symbol("GVL_Twin.nHeartbeat")
    heartbeat.write(31)
    assert heartbeat.read() == 31


def test_block_reads_of_hundreds_of_ring_records(
    plc: pyads.Connection, controller: ProcessImage
) -> None:
    n = 500
    records = np.zeros(n, COMMAND_DTYPE)
    records["nCycle"] = np.arange(1000, 1000 + n)
    records["fAxisCmd"] = np.random.default_rng(5).normal(size=(n, 5))
    raw = records.tobytes()
    buffer_type = ctypes.c_ubyte * len(raw)
    offset = COMMANDS.offset + 100 * COMMAND_DTYPE.itemsize
    plc.write(INDEXGROUP_DATA, offset, buffer_type.from_buffer_copy(raw), buffer_type)
    back = plc.read(INDEXGROUP_DATA, offset, buffer_type, return_ctypes=True)
    assert bytes(back) == raw  # 72 kB in one Read
    samples = np.zeros(n, SAMPLE_DTYPE)
    samples["nCycle"] = np.arange(n)
    samples["fTtpError"] = np.linspace(0, 1e-5, n)
    controller.write(SAMPLES.offset, samples.tobytes())
    sample_type = ctypes.c_ubyte * (n * SAMPLE_DTYPE.itemsize)
    got = plc.read(INDEXGROUP_DATA, SAMPLES.offset, sample_type, return_ctypes=True)
    decoded = np.frombuffer(bytes(got), SAMPLE_DTYPE)
    np.testing.assert_array_equal(decoded["nCycle"], samples["nCycle"])
    np.testing.assert_allclose(decoded["fTtpError"], samples["fTtpError"], rtol=0, atol=0)
    assert plc.read_by_name("GVL_Twin.aCommands[101].nCycle", pyads.PLCTYPE_ULINT) == 1001


# =============================================================================================
# Errors
# =============================================================================================


def test_errors_come_back_with_their_codes_and_the_connection_survives(
    plc: pyads.Connection,
) -> None:
    assert ads_error(lambda: plc.read_by_name("GVL_Twin.nope", pyads.PLCTYPE_UDINT)) == (
        E.SYMBOL_NOT_FOUND
    )
    assert ads_error(
        lambda: plc.write_by_name("GVL_Twin.stStatus.nCycle", 1, pyads.PLCTYPE_ULINT)
    ) == (E.INVALID_ACCESS)
    assert ads_error(
        lambda: plc.write(
            INDEXGROUP_DATA, symbol("GVL_Twin.nCmdReadIndex").offset, 1, pyads.PLCTYPE_ULINT
        )
    ) == (E.INVALID_ACCESS)
    assert ads_error(lambda: plc.read_by_name("GVL_Twin.nHeartbeat", pyads.PLCTYPE_ULINT)) == (
        E.INVALID_SIZE
    )
    assert ads_error(lambda: plc.read(INDEXGROUP_DATA, IMAGE_SIZE, pyads.PLCTYPE_UDINT)) == (
        E.INVALID_INDEX_OFFSET
    )
    assert ads_error(lambda: plc.read(0x1234, 0, pyads.PLCTYPE_UDINT)) == E.INVALID_INDEX_GROUP
    assert plc.read_state() == (pyads.ADSSTATE_RUN, 0)
    assert plc.read_by_name("GVL_Twin.nHeartbeat", pyads.PLCTYPE_UDINT) is not None


def test_unknown_ams_port_is_0x6(server: ServerProcess, plc: pyads.Connection) -> None:
    other = pyads.Connection(NET_ID, 852, server.address)
    other.open()
    try:
        assert ads_error(other.read_state) == E.TARGET_PORT_NOT_FOUND
    finally:
        other.close()
    assert plc.read_state()[0] == pyads.ADSSTATE_RUN


def test_system_service_port(server: ServerProcess) -> None:
    system = pyads.Connection(NET_ID, pyads.PORT_SYSTEMSERVICE, server.address)
    system.open()
    try:
        assert system.read_state()[0] == pyads.ADSSTATE_RUN
        raw = system.read(0xF0, 0, ctypes.c_ubyte * 16, return_ctypes=True)
        assert struct.unpack_from("<H", bytes(raw))[0] == pyads.ADSSTATE_RUN
    finally:
        system.close()


def test_a_corrupt_stream_closes_only_that_connection(
    server: ServerProcess, plc: pyads.Connection
) -> None:
    with socket.create_connection((server.host, server.port), timeout=5) as raw:
        raw.sendall(b"\x00\x00" + struct.pack("<I", 0x7FFFFFFF) + b"garbage")
        assert raw.recv(100) == b""  # closed by the server
    assert plc.read_state() == (pyads.ADSSTATE_RUN, 0)


# =============================================================================================
# Notifications
# =============================================================================================


def test_on_change_notifications_are_delivered_and_stop_when_deleted(
    plc: pyads.Connection,
) -> None:
    got: list[int] = []

    @plc.notification(pyads.PLCTYPE_UDINT)
    def callback(handle: int, name: str, timestamp: Any, value: int) -> None:
        got.append(value)

    plc.write_by_name("GVL_Twin.nHeartbeat", 100, pyads.PLCTYPE_UDINT)
    attr = pyads.NotificationAttrib(4, pyads.ADSTRANS_SERVERONCHA, max_delay=0, cycle_time=1)
    handles = plc.add_device_notification("GVL_Twin.nHeartbeat", attr, callback)
    assert handles is not None
    assert wait_for(lambda: got == [100])  # the current value, once
    for value in (101, 102, 103):
        plc.write_by_name("GVL_Twin.nHeartbeat", value, pyads.PLCTYPE_UDINT)
        assert wait_for(lambda v=value: got[-1:] == [v])  # type: ignore[misc]
    assert got == [100, 101, 102, 103]
    plc.del_device_notification(*handles)
    plc.write_by_name("GVL_Twin.nHeartbeat", 104, pyads.PLCTYPE_UDINT)
    drain_notifications(plc)
    assert got[-1] == 103


def test_on_change_follows_the_controller(plc: pyads.Connection, controller: ProcessImage) -> None:
    got: list[int] = []

    @plc.notification(pyads.PLCTYPE_ULINT)
    def callback(handle: int, name: str, timestamp: Any, value: int) -> None:
        got.append(value)

    publish(controller, nCycle=1)
    attr = pyads.NotificationAttrib(8, pyads.ADSTRANS_SERVERONCHA, max_delay=0, cycle_time=2)
    handles = plc.add_device_notification("GVL_Twin.stStatus.nCycle", attr, callback)
    assert handles is not None
    try:
        assert wait_for(lambda: got[:1] == [1])
        publish(controller, nCycle=2)
        assert wait_for(lambda: got[-1:] == [2])
    finally:
        plc.del_device_notification(*handles)


def test_cyclic_notifications(plc: pyads.Connection) -> None:
    stamps: list[Any] = []

    @plc.notification(pyads.PLCTYPE_ULINT)
    def callback(handle: int, name: str, timestamp: Any, value: int) -> None:
        stamps.append(timestamp)

    attr = pyads.NotificationAttrib(8, pyads.ADSTRANS_SERVERCYCLE, max_delay=0, cycle_time=10)
    handles = plc.add_device_notification(
        (INDEXGROUP_DATA, symbol("GVL_Twin.nSampleReadIndex").offset), attr, callback
    )
    assert handles is not None
    try:
        assert wait_for(lambda: len(stamps) >= 20, timeout_s=10.0)
    finally:
        plc.del_device_notification(*handles)
    count = len(stamps)
    assert stamps == sorted(stamps) and stamps[0].tzinfo is not None
    # The server stamps each sample when it takes it: about 10 ms apart whatever the client's
    # load (a late notifier cycle is followed by one on its grid, hence the median).
    gaps_ms = sorted((b - a).total_seconds() * 1e3 for a, b in itertools.pairwise(stamps))
    assert 5.0 <= gaps_ms[len(gaps_ms) // 2] <= 50.0
    drain_notifications(plc)
    assert len(stamps) == count  # deleted: no more samples


# =============================================================================================
# Several clients
# =============================================================================================

SECOND_CLIENT = textwrap.dedent(
    """
    import sys, pyads
    plc = pyads.Connection(sys.argv[1], 851, sys.argv[2])
    plc.open()
    for i in range(300):
        plc.write_by_name("GVL_Twin.stControl.nSequence", i, pyads.PLCTYPE_UDINT)
        assert plc.read_by_name("GVL_Twin.stControl.nSequence", pyads.PLCTYPE_UDINT) == i
    plc.close()
    print("ok", i + 1)
    """
)


def test_two_concurrent_clients_are_both_served(
    server: ServerProcess, plc: pyads.Connection
) -> None:
    other = subprocess.Popen(
        [sys.executable, "-c", SECOND_CLIENT, NET_ID, server.address],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    stop = threading.Event()
    mine: list[int] = []

    def hammer() -> None:
        while not stop.is_set():
            plc.write_by_name("GVL_Twin.nSampleReadIndex", len(mine), pyads.PLCTYPE_ULINT)
            mine.append(plc.read_by_name("GVL_Twin.nSampleReadIndex", pyads.PLCTYPE_ULINT))

    thread = threading.Thread(target=hammer)
    thread.start()
    try:
        out, err = other.communicate(timeout=60)
    finally:
        stop.set()
        thread.join(10)
    assert other.returncode == 0, err
    assert out.split() == ["ok", "300"]
    assert len(mine) > 10 and mine == list(range(len(mine)))


def test_two_emulators_on_127_0_0_2_and_127_0_0_3() -> None:
    port = free_port("127.0.0.2")
    servers = [start_server(port, host=host) for host in ("127.0.0.2", "127.0.0.3")]
    connections = [pyads.Connection(s.net_id, pyads.PORT_TC3PLC1, s.address) for s in servers]
    try:
        for i, c in enumerate(connections):
            c.open()
            c.write_by_name("GVL_Twin.nHeartbeat", 1000 + i, pyads.PLCTYPE_UDINT)
        for i, c in enumerate(connections):
            assert c.read_by_name("GVL_Twin.nHeartbeat", pyads.PLCTYPE_UDINT) == 1000 + i
    finally:
        for c in connections:
            c.close()
        for s in servers:
            s.stop()
