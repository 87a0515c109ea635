"""ADS protocol numbers, spelled as pyads (and Beckhoff's ``AdsDef.h``/``TcAdsDef.h``) spell them.

Plain ``int`` constants where pyads has plain constants; ``IntEnum`` where the server switches on
the value (commands, AMS/TCP commands, ADS states, error codes).
"""

from __future__ import annotations

from enum import IntEnum

# The numbers the twin's client uses too are defined once, in shared; re-exported here.
from shared.ads_numbers import ADSIGRP_SUMUP_READ as ADSIGRP_SUMUP_READ
from shared.ads_numbers import ADSIGRP_SUMUP_READWRITE as ADSIGRP_SUMUP_READWRITE
from shared.ads_numbers import ADSIGRP_SUMUP_WRITE as ADSIGRP_SUMUP_WRITE
from shared.ads_numbers import ADSIGRP_SYM_INFOBYNAMEEX as ADSIGRP_SYM_INFOBYNAMEEX
from shared.ads_numbers import ADST_BIGTYPE as ADST_BIGTYPE
from shared.ads_numbers import AMS_TCP_PORT as AMS_TCP_PORT
from shared.ads_numbers import INDEXGROUP_DATA as INDEXGROUP_DATA
from shared.ads_numbers import MAX_ADS_SUB_COMMANDS as MAX_ADS_SUB_COMMANDS
from shared.ads_numbers import PORT_TC3PLC1 as PORT_TC3PLC1

# --- reserved index groups (pyads.constants, TcAdsDef.h) -------------------------------------
ADSIGRP_SYM_HNDBYNAME = 0xF003
ADSIGRP_SYM_VALBYNAME = 0xF004
ADSIGRP_SYM_VALBYHND = 0xF005
ADSIGRP_SYM_RELEASEHND = 0xF006
ADSIGRP_SYM_VERSION = 0xF008
ADSIGRP_SYM_UPLOAD = 0xF00B
ADSIGRP_SYM_UPLOADINFO = 0xF00C
ADSIGRP_SYM_DT_UPLOAD = 0xF00E
ADSIGRP_SYM_UPLOADINFO2 = 0xF00F
# Not in pyads 3.6.0; name and value from Beckhoff's TcAdsDef.h.
ADSIGRP_SYM_DT_INFOBYNAMEEX = 0xF011
ADSIGRP_DEVICE_DATA = 0xF100
ADSIOFFS_DEVDATA_ADSSTATE = 0x0000
ADSIOFFS_DEVDATA_DEVSTATE = 0x0002


# --- AMS ports and the TCP port -----------------------------------------------------------
PORT_SYSTEMSERVICE = 10000

# --- AMS header state flags ---------------------------------------------------------------
ADSSTATEFLAG_REQRESP = 0x0001
ADSSTATEFLAG_COMMAND = 0x0004
ADSSTATEFLAG_UDP = 0x0040
#: State flags of a request (AdsLib ``AoEHeader::AMS_REQUEST``).
STATE_FLAGS_REQUEST = ADSSTATEFLAG_COMMAND
#: State flags of a response (AdsLib ``AoEHeader::AMS_RESPONSE``).
STATE_FLAGS_RESPONSE = ADSSTATEFLAG_COMMAND | ADSSTATEFLAG_REQRESP

# --- ADS data type ids (pyads ``ADST_*``) ---------------------------------------------------
ADST_VOID = 0
ADST_INT16 = 2
ADST_INT32 = 3
ADST_REAL32 = 4
ADST_REAL64 = 5
ADST_INT8 = 16
ADST_UINT8 = 17
ADST_UINT16 = 18
ADST_UINT32 = 19
ADST_INT64 = 20
ADST_UINT64 = 21
ADST_STRING = 30
ADST_WSTRING = 31
ADST_REAL80 = 32
ADST_BIT = 33

# --- notification transmission modes (pyads ``ADSTRANS_*``) --------------------------------
ADSTRANS_NOTRANS = 0
ADSTRANS_CLIENTCYCLE = 1
ADSTRANS_CLIENT1REQ = 2
ADSTRANS_SERVERCYCLE = 3
ADSTRANS_SERVERONCHA = 4

# --- symbol entry flags (pyads ``ADSSYMBOLFLAG_*``; the rest from ads-client/TwinCAT.Ads) ----
ADSSYMBOLFLAG_PERSISTENT = 0x0001
ADSSYMBOLFLAG_BITVALUE = 0x0002
ADSSYMBOLFLAG_REFERENCETO = 0x0004
ADSSYMBOLFLAG_TYPEGUID = 0x0008
ADSSYMBOLFLAG_TCCOMIFACEPTR = 0x0010
ADSSYMBOLFLAG_READONLY = 0x0020
ADSSYMBOLFLAG_CONTEXTMASK = 0x0F00
ADSSYMBOLFLAG_ATTRIBUTES = 0x1000
ADSSYMBOLFLAG_EXTENDEDFLAGS = 0x8000

# --- data type entry flags (``ADSDATATYPEFLAG_*``, TwinCAT.Ads via ads-client) ----------------
ADSDATATYPEFLAG_DATATYPE = 0x0001
ADSDATATYPEFLAG_DATAITEM = 0x0002
ADSDATATYPEFLAG_REFERENCETO = 0x0004
ADSDATATYPEFLAG_METHODDEREF = 0x0008
ADSDATATYPEFLAG_BITVALUES = 0x0020
ADSDATATYPEFLAG_PROPITEM = 0x0040
ADSDATATYPEFLAG_TYPEGUID = 0x0080
ADSDATATYPEFLAG_PERSISTENT = 0x0100
ADSDATATYPEFLAG_COPYMASK = 0x0200
ADSDATATYPEFLAG_TCCOMIFACEPTR = 0x0400
ADSDATATYPEFLAG_METHODINFOS = 0x0800
ADSDATATYPEFLAG_ATTRIBUTES = 0x1000
ADSDATATYPEFLAG_ENUMINFOS = 0x2000
ADSDATATYPEFLAG_ALIGNED = 0x00010000
ADSDATATYPEFLAG_STATIC = 0x00020000


class AmsTcpCommand(IntEnum):
    """First field of the 6-byte AMS/TCP header (ads-client ``AMS_HEADER_FLAG``)."""

    AMS_CMD = 0x0000  #: an AMS packet (AMS header + ADS data) follows
    PORT_CLOSE = 0x0001
    PORT_CONNECT = 0x1000
    ROUTER_NOTE = 0x1001
    GET_LOCAL_NETID = 0x1002


class AdsCommand(IntEnum):
    """ADS command id of the AMS header (pyads ``ADSCOMMAND_*``, AdsLib ``AoEHeader``)."""

    INVALID = 0x00
    READ_DEVICE_INFO = 0x01
    READ = 0x02
    WRITE = 0x03
    READ_STATE = 0x04
    WRITE_CONTROL = 0x05
    ADD_DEVICE_NOTIFICATION = 0x06
    DELETE_DEVICE_NOTIFICATION = 0x07
    DEVICE_NOTIFICATION = 0x08
    READ_WRITE = 0x09


class AdsState(IntEnum):
    """ADS state of a device (pyads ``ADSSTATE_*``)."""

    INVALID = 0
    IDLE = 1
    RESET = 2
    INIT = 3
    START = 4
    RUN = 5
    STOP = 6
    SAVECFG = 7
    LOADCFG = 8
    POWERFAILURE = 9
    POWERGOOD = 10
    ERROR = 11
    SHUTDOWN = 12
    SUSPEND = 13
    RESUME = 14
    CONFIG = 15
    RECONFIG = 16


class AdsErrorCode(IntEnum):
    """ADS return codes a server sends, each with Beckhoff's name and meaning.

    Values and meanings are those of Beckhoff's ``AdsDef.h``/``TcError.h`` and pyads'
    ``ERROR_CODES``. ``message`` gives the official text. 0x745 (client timeout) is deliberately
    absent: it is produced by clients and never travels on the wire.
    """

    NO_ERROR = 0x000  #: ADSERR_NOERR
    TARGET_PORT_NOT_FOUND = 0x006  #: GLOBALERR_TARGET_PORT
    TARGET_MACHINE_NOT_FOUND = 0x007  #: GLOBALERR_MISSING_ROUTE
    UNKNOWN_COMMAND_ID = 0x008  #: ERR_UNKNOWNCMDID
    INVALID_AMS_LENGTH = 0x00E  #: ERR_INVALIDAMSLENGTH
    DEVICE_ERROR = 0x700  #: ADSERR_DEVICE_ERROR
    SERVICE_NOT_SUPPORTED = 0x701  #: ADSERR_DEVICE_SRVNOTSUPP
    INVALID_INDEX_GROUP = 0x702  #: ADSERR_DEVICE_INVALIDGRP
    INVALID_INDEX_OFFSET = 0x703  #: ADSERR_DEVICE_INVALIDOFFSET
    INVALID_ACCESS = 0x704  #: ADSERR_DEVICE_INVALIDACCESS (e.g. write to read-only)
    INVALID_SIZE = 0x705  #: ADSERR_DEVICE_INVALIDSIZE
    INVALID_DATA = 0x706  #: ADSERR_DEVICE_INVALIDDATA
    NOT_READY = 0x707  #: ADSERR_DEVICE_NOTREADY
    BUSY = 0x708  #: ADSERR_DEVICE_BUSY
    NO_MEMORY = 0x70A  #: ADSERR_DEVICE_NOMEMORY
    INVALID_PARAMETER = 0x70B  #: ADSERR_DEVICE_INVALIDPARM
    NOT_FOUND = 0x70C  #: ADSERR_DEVICE_NOTFOUND
    SYMBOL_NOT_FOUND = 0x710  #: ADSERR_DEVICE_SYMBOLNOTFOUND
    SYMBOL_VERSION_INVALID = 0x711  #: ADSERR_DEVICE_SYMBOLVERSIONINVALID
    INVALID_STATE = 0x712  #: ADSERR_DEVICE_INVALIDSTATE
    TRANS_MODE_NOT_SUPPORTED = 0x713  #: ADSERR_DEVICE_TRANSMODENOTSUPP
    NOTIFICATION_HANDLE_INVALID = 0x714  #: ADSERR_DEVICE_NOTIFYHNDINVALID
    CLIENT_UNKNOWN = 0x715  #: ADSERR_DEVICE_CLIENTUNKNOWN
    NO_MORE_HANDLES = 0x716  #: ADSERR_DEVICE_NOMOREHDLS
    INVALID_WATCH_SIZE = 0x717  #: ADSERR_DEVICE_INVALIDWATCHSIZE
    NOT_INITIALIZED = 0x718  #: ADSERR_DEVICE_NOTINIT
    TIMEOUT = 0x719  #: ADSERR_DEVICE_TIMEOUT
    INVALID_ARRAY_INDEX = 0x721  #: ADSERR_DEVICE_INVALIDARRAYIDX
    SYMBOL_NOT_ACTIVE = 0x722  #: ADSERR_DEVICE_SYMBOLNOTACTIVE
    ACCESS_DENIED = 0x723  #: ADSERR_DEVICE_ACCESSDENIED

    @property
    def message(self) -> str:
        """Beckhoff's description of this code."""
        return _ERROR_MESSAGES[self]


_ERROR_MESSAGES: dict[AdsErrorCode, str] = {
    AdsErrorCode.NO_ERROR: "no error",
    AdsErrorCode.TARGET_PORT_NOT_FOUND: "target port not found - ADS server not started",
    AdsErrorCode.TARGET_MACHINE_NOT_FOUND: "target machine not found - missing ADS routes",
    AdsErrorCode.UNKNOWN_COMMAND_ID: "unknown command ID",
    AdsErrorCode.INVALID_AMS_LENGTH: "invalid AMS length",
    AdsErrorCode.DEVICE_ERROR: "error class <device error>",
    AdsErrorCode.SERVICE_NOT_SUPPORTED: "service is not supported by server",
    AdsErrorCode.INVALID_INDEX_GROUP: "invalid index group",
    AdsErrorCode.INVALID_INDEX_OFFSET: "invalid index offset",
    AdsErrorCode.INVALID_ACCESS: "reading/writing not permitted",
    AdsErrorCode.INVALID_SIZE: "parameter size not correct",
    AdsErrorCode.INVALID_DATA: "invalid parameter value(s)",
    AdsErrorCode.NOT_READY: "device is not in a ready state",
    AdsErrorCode.BUSY: "device is busy",
    AdsErrorCode.NO_MEMORY: "out of memory",
    AdsErrorCode.INVALID_PARAMETER: "invalid parameter value(s)",
    AdsErrorCode.NOT_FOUND: "not found (files, ...)",
    AdsErrorCode.SYMBOL_NOT_FOUND: "symbol not found",
    AdsErrorCode.SYMBOL_VERSION_INVALID: "symbol version invalid",
    AdsErrorCode.INVALID_STATE: "server is in invalid state",
    AdsErrorCode.TRANS_MODE_NOT_SUPPORTED: "AdsTransMode not supported",
    AdsErrorCode.NOTIFICATION_HANDLE_INVALID: "notification handle is invalid",
    AdsErrorCode.CLIENT_UNKNOWN: "notification client not registered",
    AdsErrorCode.NO_MORE_HANDLES: "no more notification handles",
    AdsErrorCode.INVALID_WATCH_SIZE: "size for watch too big",
    AdsErrorCode.NOT_INITIALIZED: "device not initialized",
    AdsErrorCode.TIMEOUT: "device has a timeout",
    AdsErrorCode.INVALID_ARRAY_INDEX: "invalid array index",
    AdsErrorCode.SYMBOL_NOT_ACTIVE: "symbol not active",
    AdsErrorCode.ACCESS_DENIED: "access denied",
}
