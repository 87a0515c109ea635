"""Helpers of the ADS server tests: a free TCP port, the server as a separate OS process or
served in-process (``running``), and encoded request packets built with the codec.
"""

from __future__ import annotations

import asyncio
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path

from rt_controller.ads import codec
from rt_controller.ads.codec import AmsHeader, AmsNetId
from rt_controller.ads.constants import PORT_TC3PLC1, STATE_FLAGS_REQUEST
from rt_controller.ads.server import serve
from rt_controller.image import ProcessImage
from rt_controller.settings import AdsServerSettings

ROOT = Path(__file__).resolve().parents[3]
READY = "ads server listening on "
IMAGE_LINE = "created process image "
CLIENT = AmsNetId.from_str("127.0.0.1.1.1")
SERVER = AmsNetId.from_str("127.0.0.1.1.1")


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (bind to port 0, read it back, release it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


@dataclass
class ServerProcess:
    """``python -m rt_controller.ads.server --create-image`` running in its own process."""

    proc: subprocess.Popen[str]
    host: str
    port: int
    net_id: str
    image_name: str
    lines: list[str] = field(default_factory=list)

    @property
    def address(self) -> str:
        """``host:port`` as pyads takes it."""
        return f"{self.host}:{self.port}"

    def stop(self) -> int:
        """SIGTERM by PID, wait; SIGKILL if it does not exit. Returns the exit code."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5)
        return int(self.proc.returncode)


def start_server(
    port: int | None = None,
    host: str = "127.0.0.1",
    net_id: str | None = None,
    extra: tuple[str, ...] = (),
    timeout_s: float = 20.0,
) -> ServerProcess:
    """Start the server process and wait for its ready line (stderr)."""
    port = free_port(host) if port is None else port
    net_id = net_id or f"{host}.1.1"
    cmd = [
        sys.executable,
        "-m",
        "rt_controller.ads.server",
        "--create-image",
        "--bind",
        host,
        "--port",
        str(port),
        "--net-id",
        net_id,
        *extra,
    ]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True
    )
    assert proc.stderr is not None
    lines: list[str] = []
    ready = threading.Event()
    image_name: list[str] = []

    def drain() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line.rstrip("\n"))
            if IMAGE_LINE in line:
                image_name.append(line.split(IMAGE_LINE, 1)[1].strip())
            if READY in line:
                ready.set()
        ready.set()

    threading.Thread(target=drain, daemon=True).start()
    deadline = time.monotonic() + timeout_s
    while not ready.wait(0.05):
        if time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"ADS server did not get ready: {lines}")
    if proc.poll() is not None or not image_name:
        raise RuntimeError(f"ADS server exited early ({proc.returncode}): {lines}")
    return ServerProcess(proc, host, port, net_id, image_name[0], lines)


def packet(
    command: int,
    data: bytes = b"",
    *,
    target_port: int = PORT_TC3PLC1,
    source: AmsNetId = CLIENT,
    source_port: int = 30000,
    invoke_id: int = 7,
    state_flags: int = STATE_FLAGS_REQUEST,
    data_length: int | None = None,
) -> bytes:
    """An AMS packet (32-byte header + ADS data), what the framer hands the dispatcher."""
    header = AmsHeader(
        SERVER,
        target_port,
        source,
        source_port,
        command,
        state_flags,
        len(data) if data_length is None else data_length,
        0,
        invoke_id,
    )
    return codec.encode_ams_header(header) + data


def frame(command: int, data: bytes = b"", **kw: int) -> bytes:
    """A whole AMS/TCP frame (6-byte prefix + packet)."""
    pkt = packet(command, data, **kw)  # type: ignore[arg-type]
    return codec.encode_ams_tcp_frame(0, pkt)


def read_req(group: int, offset: int, length: int) -> bytes:
    return struct.pack("<III", group, offset, length)


def write_req(group: int, offset: int, data: bytes) -> bytes:
    return struct.pack("<III", group, offset, len(data)) + data


def rw_req(group: int, offset: int, read_length: int, data: bytes) -> bytes:
    return struct.pack("<IIII", group, offset, read_length, len(data)) + data


def notification_req(
    group: int, offset: int, length: int, mode: int, cycle_100ns: int = 0
) -> bytes:
    return struct.pack("<IIIIII", group, offset, length, mode, 0, cycle_100ns) + bytes(16)


@asynccontextmanager
async def running(config: AdsServerSettings, image: ProcessImage) -> AsyncIterator[None]:
    """``serve()`` in this event loop until the block ends; it accepts connections on entry."""
    stop = asyncio.Event()
    task = asyncio.create_task(serve(config, image, stop))
    for _ in range(200):
        try:
            _, w = await asyncio.open_connection(config.bind_host, config.tcp_port)
        except OSError:
            await asyncio.sleep(0.01)
            continue
        w.close()
        break
    try:
        yield
    finally:
        stop.set()
        await asyncio.wait_for(task, 5)


async def request(
    reader: asyncio.StreamReader, writer: asyncio.StreamWriter, raw: bytes
) -> tuple[AmsHeader, bytes]:
    """Send one frame, read one reply frame: (AMS header, ADS data)."""
    writer.write(raw)
    head = await asyncio.wait_for(reader.readexactly(6), 5)
    length = codec.decode_ams_tcp_header(head).length
    header, data = codec.decode_ams_packet(await reader.readexactly(length))
    return header, bytes(data)


async def closed_by_server(reader: asyncio.StreamReader, timeout_s: float = 5.0) -> bool:
    """True once the server has closed (or reset) the connection, within ``timeout_s``."""
    try:
        return await asyncio.wait_for(reader.read(1), timeout_s) == b""
    except ConnectionResetError:
        return True
