"""AdsServerSettings validation and ``serve()`` in-process over real loopback sockets:
ready line, admission (allowed hosts, connection limit), NetId allow-list, heartbeat, shutdown."""

from __future__ import annotations

import asyncio
import logging
import struct
from collections.abc import Awaitable, Callable, Iterator
from typing import Any

import pytest
from ads_server_helpers import closed_by_server, frame, free_port, read_req, request, running
from pydantic import ValidationError

from rt_controller.ads.codec import AmsNetId
from rt_controller.ads.constants import AdsCommand, AdsErrorCode
from rt_controller.image import SERVER_HEARTBEAT_OFFSET, ProcessImage
from rt_controller.settings import AdsServerSettings, RtSettings, build_ads_settings
from shared.ads_contract import INDEXGROUP_DATA
from shared.errors import ConfigError


@pytest.fixture(scope="module")
def image() -> Iterator[ProcessImage]:
    img = ProcessImage.create()
    yield img
    img.close()


def test_config_defaults() -> None:
    config = AdsServerSettings()
    assert (config.bind_host, config.tcp_port) == ("127.0.0.1", 48898)
    assert config.net_id == "127.0.0.1.1.1"
    assert config.max_notifications_per_client == 550
    assert config.max_handles_per_client == 1000
    assert config.notification_min_cycle_ms == 1.0
    assert AdsServerSettings(bind_host="127.0.0.2").net_id == "127.0.0.2.1.1"
    padded = AdsServerSettings(ams_net_id=" 10.99.0.1.1.1 ", allowed_net_ids=(" 1.2.3.4.5.6",))
    assert padded.net_id == "10.99.0.1.1.1" and padded.allowed_net_ids == ("1.2.3.4.5.6",)


def test_the_controller_settings_carry_the_server_settings() -> None:
    """One tree: RtSettings is AdsServerSettings plus the loop's fields; its ``ads`` part is
    what the supervisor hands the server, with no field copied by hand."""
    files = {
        "machine_file": "well_damped_ac_head",
        "plant_file": "mismatch",
    }
    rt = RtSettings(bind_host="127.0.0.3", max_connections=3, **files)  # type: ignore[arg-type]
    assert set(AdsServerSettings.model_fields) < set(RtSettings.model_fields)
    ads = rt.ads
    assert type(ads) is AdsServerSettings
    assert (ads.bind_host, ads.max_connections, ads.net_id) == ("127.0.0.3", 3, "127.0.0.3.1.1")
    assert AdsServerSettings.model_validate_json(ads.model_dump_json()) == ads
    assert ads.model_dump() == {n: getattr(rt, n) for n in AdsServerSettings.model_fields}


@pytest.mark.parametrize(
    "kwargs",
    [
        {"bind_host": "localhost"},
        {"tcp_port": 70000},
        {"ams_net_id": "1.2.3"},
        {"allowed_net_ids": ("1.2.3.4.5",)},
        {"allowed_hosts": ("host.example",)},
        {"max_connections": 0},
        {"max_notifications_per_client": 0},
        {"max_handles_per_client": 0},
        {"max_sum_commands": 0},
        {"max_frame_bytes": 10},
        {"notification_min_cycle_ms": 0.0},
        {"notification_first_delay_ms": -1.0},
        {"write_buffer_high_bytes": 0},
    ],
)
def test_config_is_validated(kwargs: dict[str, Any]) -> None:
    with pytest.raises(ValidationError, match=next(iter(kwargs))):
        AdsServerSettings(**kwargs)
    with pytest.raises(ConfigError, match=r"^invalid settings: "):
        build_ads_settings(**kwargs)


def run(coro: Callable[[], Awaitable[None]]) -> None:
    asyncio.run(coro())  # type: ignore[arg-type]


def test_serve_answers_logs_ready_and_stamps_the_heartbeat(
    image: ProcessImage, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, "rt_controller.ads.server")
    port = free_port()
    config = AdsServerSettings(tcp_port=port)

    async def main() -> None:
        async with running(config, image):
            image.set_u64(SERVER_HEARTBEAT_OFFSET, 0)
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            _header, data = await request(reader, writer, frame(AdsCommand.READ_STATE))
            assert struct.unpack("<IHH", data) == (0, 5, 0)
            assert image.get_u64(SERVER_HEARTBEAT_OFFSET) > 0
            writer.close()

    run(main)
    ready = [r.getMessage() for r in caplog.records if "listening" in r.getMessage()]
    assert ready == [f"ads server listening on 127.0.0.1:{port} net id 127.0.0.1.1.1"]


def test_hosts_outside_the_allow_list_are_closed_at_accept(image: ProcessImage) -> None:
    port = free_port()
    config = AdsServerSettings(bind_host="127.0.0.1", tcp_port=port, allowed_hosts=("127.0.0.3",))

    async def main() -> None:
        async with running(config, image):
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            writer.write(frame(AdsCommand.READ_STATE))
            assert await closed_by_server(reader)
            writer.close()
            reader, writer = await asyncio.open_connection(
                "127.0.0.1", port, local_addr=("127.0.0.3", 0)
            )
            _, data = await request(reader, writer, frame(AdsCommand.READ_STATE))
            assert struct.unpack("<I", data[:4]) == (0,)
            writer.close()

    run(main)


def test_beyond_max_connections_the_newest_is_closed(
    image: ProcessImage, caplog: pytest.LogCaptureFixture
) -> None:
    port = free_port()
    config = AdsServerSettings(tcp_port=port, max_connections=2)

    async def main() -> None:
        async with running(config, image):
            first = await asyncio.open_connection("127.0.0.1", port)
            second = await asyncio.open_connection("127.0.0.1", port)
            await request(*first, frame(AdsCommand.READ_STATE))
            await request(*second, frame(AdsCommand.READ_STATE))
            third_reader, third_writer = await asyncio.open_connection("127.0.0.1", port)
            assert await closed_by_server(third_reader)
            await request(*first, frame(AdsCommand.READ_STATE))  # the others still work
            first[1].close()
            # A slot frees up once the server has seen the close: until then a new
            # connection is refused (closed at once), so try again, bounded.
            for _ in range(500):
                fourth = await asyncio.open_connection("127.0.0.1", port)
                try:
                    await request(*fourth, frame(AdsCommand.READ_STATE))
                    break
                except (asyncio.IncompleteReadError, ConnectionError):
                    fourth[1].close()
                    await asyncio.sleep(0.01)
            else:
                raise AssertionError("no slot came free after the first connection closed")
            for w in (second[1], third_writer, fourth[1]):
                w.close()

    run(main)
    assert any("max_connections" in r.getMessage() for r in caplog.records)


def test_source_net_ids_outside_the_allow_list_get_0x6(image: ProcessImage) -> None:
    port = free_port()
    config = AdsServerSettings(tcp_port=port, allowed_net_ids=("10.1.1.1.1.1",))
    good = AmsNetId.from_str("10.1.1.1.1.1")

    async def main() -> None:
        async with running(config, image):
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            read = read_req(INDEXGROUP_DATA, 0, 4)
            header, data = await request(reader, writer, frame(AdsCommand.READ, read))
            assert header.error_code == AdsErrorCode.TARGET_PORT_NOT_FOUND and data == b""
            header, data = await request(
                reader,
                writer,
                frame(AdsCommand.READ, read, source=good),  # type: ignore[arg-type]
            )
            assert header.error_code == 0 and data == struct.pack("<II", 0, 4) + bytes(4)
            writer.close()

    run(main)


def test_serve_stops_with_clients_connected(image: ProcessImage) -> None:
    port = free_port()
    config = AdsServerSettings(tcp_port=port)

    async def main() -> None:
        async with running(config, image):
            reader, _ = await asyncio.open_connection("127.0.0.1", port)
        assert await closed_by_server(reader)

    run(main)
