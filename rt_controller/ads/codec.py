"""Pure ADS codec: AMS/TCP and AMS headers, ADS request payloads and response payloads.

Bytes in, frozen dataclasses out, and back; no I/O. Decoders raise only
:class:`~shared.errors.ProtocolError`; encoders write little-endian through module-level
:class:`struct.Struct` objects. This module gathers the codec's one-job modules under one name:
:mod:`~rt_controller.ads.ams` (AMS/TCP and AMS headers, NetIds, whole frames, the reply frames
of the server's fast paths), :mod:`~rt_controller.ads.payloads` (command requests and
responses, device notifications), :mod:`~rt_controller.ads.sums` (sum commands),
:mod:`~rt_controller.ads.entries` (symbol and data-type entries, uploads) and
:mod:`~rt_controller.ads.primitives` (buffer type, size checks, PLC strings). Each byte layout
lives in exactly one of them.

Typical server flow (one AMS/TCP frame whose command is 0, see :mod:`rt_controller.ads.framer`)::

    header, data = decode_ams_packet(frame.payload)
    request = decode_request(header.command_id, data)      # ProtocolError if malformed
    reply = encode_read_response(AdsErrorCode.NO_ERROR, value_bytes)
    transport.write(encode_response_frame(header, reply))

Conventions: every ``result`` / ``error_code`` is an ADS return code
(:class:`~rt_controller.ads.constants.AdsErrorCode` or a plain ``int``); lengths are bytes;
``*_100ns`` fields are in units of 100 ns as on the wire; strings are Windows-1252 (TwinCAT's
``STRING`` encoding) and NUL-terminated on the wire. Encoders trust integer arguments (an
out-of-range value raises :class:`struct.error`); the checks they do make raise
:class:`ProtocolError`.
"""

from __future__ import annotations

from rt_controller.ads.ams import (
    AMS_FRAME_HEAD_SIZE,
    AMS_HEADER_SIZE,
    AMS_TCP_HEADER_SIZE,
    AmsHeader,
    AmsNetId,
    AmsTcpHeader,
    ReadableBuffer,
    decode_ams_header,
    decode_ams_packet,
    decode_ams_tcp_header,
    encode_ams_frame,
    encode_ams_header,
    encode_ams_tcp_frame,
    encode_ams_tcp_header,
    encode_data_reply_frame,
    encode_frame_head,
    encode_reply_frame,
    encode_response_frame,
    encode_response_frame_with_data,
    encode_result_reply_frame,
    encode_state_reply_frame,
    unpack_ams_header,
)
from rt_controller.ads.entries import (
    AdsDataTypeEntry,
    AdsEnumInfo,
    AdsSymbolEntry,
    ArrayInfo,
    decode_data_type_entry,
    decode_data_type_upload,
    decode_symbol_entry,
    decode_symbol_upload,
    encode_data_type_entry,
    encode_data_type_upload,
    encode_symbol_entry,
    encode_symbol_upload,
)
from rt_controller.ads.payloads import (
    FILETIME_UNIX_EPOCH,
    AddDeviceNotificationRequest,
    AdsRequest,
    DeleteDeviceNotificationRequest,
    DeviceNotification,
    NotificationSample,
    NotificationStamp,
    ReadDeviceInfoRequest,
    ReadRequest,
    ReadStateRequest,
    ReadWriteRequest,
    WriteControlRequest,
    WriteRequest,
    decode_add_device_notification_request,
    decode_delete_device_notification_request,
    decode_device_notification,
    decode_read_device_info_request,
    decode_read_request,
    decode_read_state_request,
    decode_read_write_request,
    decode_request,
    decode_write_control_request,
    decode_write_request,
    encode_add_device_notification_response,
    encode_delete_device_notification_response,
    encode_device_notification,
    encode_device_notification_frame,
    encode_error_response,
    encode_read_device_info_response,
    encode_read_response,
    encode_read_state_response,
    encode_read_write_response,
    encode_write_control_response,
    encode_write_response,
    filetime_from_unix_ns,
    unix_ns_from_filetime,
    unpack_index_head,
    unpack_read_write_head,
)
from rt_controller.ads.primitives import (
    decode_plc_string,
    encode_plc_string,
)
from rt_controller.ads.sums import (
    SumReadItem,
    SumReadWriteItem,
    SumWriteItem,
    decode_sum_read_request,
    decode_sum_read_write_request,
    decode_sum_write_request,
    encode_sum_read_response,
    encode_sum_read_write_response,
    encode_sum_write_response,
)

__all__ = [
    "AMS_FRAME_HEAD_SIZE",
    "AMS_HEADER_SIZE",
    "AMS_TCP_HEADER_SIZE",
    "FILETIME_UNIX_EPOCH",
    "AddDeviceNotificationRequest",
    "AdsDataTypeEntry",
    "AdsEnumInfo",
    "AdsRequest",
    "AdsSymbolEntry",
    "AmsHeader",
    "AmsNetId",
    "AmsTcpHeader",
    "ArrayInfo",
    "DeleteDeviceNotificationRequest",
    "DeviceNotification",
    "NotificationSample",
    "NotificationStamp",
    "ReadDeviceInfoRequest",
    "ReadRequest",
    "ReadStateRequest",
    "ReadWriteRequest",
    "ReadableBuffer",
    "SumReadItem",
    "SumReadWriteItem",
    "SumWriteItem",
    "WriteControlRequest",
    "WriteRequest",
    "decode_add_device_notification_request",
    "decode_ams_header",
    "decode_ams_packet",
    "decode_ams_tcp_header",
    "decode_data_type_entry",
    "decode_data_type_upload",
    "decode_delete_device_notification_request",
    "decode_device_notification",
    "decode_plc_string",
    "decode_read_device_info_request",
    "decode_read_request",
    "decode_read_state_request",
    "decode_read_write_request",
    "decode_request",
    "decode_sum_read_request",
    "decode_sum_read_write_request",
    "decode_sum_write_request",
    "decode_symbol_entry",
    "decode_symbol_upload",
    "decode_write_control_request",
    "decode_write_request",
    "encode_add_device_notification_response",
    "encode_ams_frame",
    "encode_ams_header",
    "encode_ams_tcp_frame",
    "encode_ams_tcp_header",
    "encode_data_type_entry",
    "encode_data_type_upload",
    "encode_delete_device_notification_response",
    "encode_device_notification",
    "encode_device_notification_frame",
    "encode_error_response",
    "encode_plc_string",
    "encode_read_device_info_response",
    "encode_read_response",
    "encode_read_state_response",
    "encode_read_write_response",
    "encode_response_frame",
    "encode_response_frame_with_data",
    "encode_sum_read_response",
    "encode_sum_read_write_response",
    "encode_sum_write_response",
    "encode_symbol_entry",
    "encode_symbol_upload",
    "encode_write_control_response",
    "encode_write_response",
    "filetime_from_unix_ns",
    "unix_ns_from_filetime",
]
# The server's raw-field fast paths (no header objects), from the same modules.
__all__ += [
    "encode_data_reply_frame",
    "encode_frame_head",
    "encode_reply_frame",
    "encode_result_reply_frame",
    "encode_state_reply_frame",
    "unpack_ams_header",
    "unpack_index_head",
    "unpack_read_write_head",
]
