"""ADS protocol numbers both processes use, spelled as pyads and Beckhoff's ``AdsDef.h`` spell
them: the twin's client sends them, the rt_controller's server answers them. Numbers only the
server needs stay in ``rt_controller/ads/constants.py``, which re-exports these."""

from __future__ import annotations

INDEXGROUP_DATA = 0x4040
"""PLC data area (pyads ``INDEXGROUP_DATA``); index offset = byte offset. Every contract
symbol lives here."""
ADSIGRP_SYM_INFOBYNAMEEX = 0xF009
"""Symbol info by name (pyads ``ADSIGRP_SYM_INFOBYNAMEEX``): an ``AdsSymbolEntry`` for a name;
the twin resolves every contract symbol with it at connect."""
ADSIGRP_SUMUP_READ = 0xF080
ADSIGRP_SUMUP_WRITE = 0xF081
ADSIGRP_SUMUP_READWRITE = 0xF082
"""Not in pyads 3.6.0; name and value from Beckhoff's ``AdsDef.h``."""
MAX_ADS_SUB_COMMANDS = 500
"""pyads/Beckhoff limit on sub-commands in one sum request (0xF080..0xF082)."""
PORT_TC3PLC1 = 851
"""AMS port of the first TwinCAT 3 PLC runtime."""
AMS_TCP_PORT = 48898
"""TCP port of the AMS router (``AdsDef.h`` ``ADS_TCP_SERVER_PORT`` = 0xBF02)."""
ADST_BIGTYPE = 65
"""ADS data type id of structs and arrays of structs (pyads ``ADST_BIGTYPE``)."""
