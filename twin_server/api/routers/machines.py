"""``/machines``: configured controllers, their latest status (100-ms poll), a push stream."""

from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator

from fastapi import APIRouter, Request
from fastapi.responses import Response, StreamingResponse

from twin_server.api.deps import MachineIdPath, MachinesDep
from twin_server.api.schemas import MachineBody

router = APIRouter(prefix="/machines", tags=["machines"])


@router.get("", summary="The configured machines")
def list_machines(machines: MachinesDep) -> list[MachineBody]:
    return [MachineBody.model_validate(machines.describe(m)) for m in machines.ids()]


@router.get("/{machine_id}", summary="One machine's configuration")
def get_machine(machine_id: MachineIdPath, machines: MachinesDep) -> MachineBody:
    return MachineBody.model_validate(machines.describe(machine_id))


@router.get(
    "/{machine_id}/status",
    summary="Latest controller status (polled every 100 ms) with link health",
    description=(
        "State, job, cycle, buffer fill, axis positions (mm, deg), latest contour errors "
        "(µm, mrad), overruns; `link.age_s` is the age of the data, `link.stale` turns true "
        "when it is older than the stale setting (0.5 s)."
    ),
)
async def get_status(machine_id: MachineIdPath, machines: MachinesDep) -> Response:
    # async and pre-serialised: this is the endpoint dashboards poll every 100 ms.
    return Response(machines.status_json(machine_id), media_type="application/json")


@router.get(
    "/{machine_id}/status/stream",
    summary="Server-sent events: the status document on every new poll",
    response_class=StreamingResponse,
)
async def stream_status(
    machine_id: MachineIdPath, request: Request, machines: MachinesDep
) -> StreamingResponse:
    machines.get(machine_id)  # 404 before the stream starts

    async def events() -> AsyncIterator[bytes]:
        version = -1
        while not await request.is_disconnected():
            await asyncio.to_thread(machines.wait_change, machine_id, version, 1.0)
            doc = machines.status(machine_id)
            if doc["version"] != version:
                version = doc["version"]
                yield f"event: status\ndata: {json.dumps(doc)}\n\n".encode()
            else:
                yield b": keep-alive\n\n"

    return StreamingResponse(
        events(), media_type="text/event-stream", headers={"Cache-Control": "no-cache"}
    )
