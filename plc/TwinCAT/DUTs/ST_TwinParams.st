(* Generated from shared/ads_contract.py by `python -m shared.plc_source`: do not edit. *)
(* ST_TwinParams: run parameters, read by the controller at START; 64 bytes *)
TYPE ST_TwinParams :
STRUCT
    fKce        : LREAL; (* +0: online feedback gain K_ce (Eq. 26) *)
    fDuMax      : ARRAY [0..4] OF LREAL; (* +8: correction limit per axis Δu_max (m, rad) *)
    fWatchdog_s : LREAL; (* +48: hold when nHeartbeat is unchanged this long (s) *)
    bFeedback   : BOOL; (* +56: online contour-error feedback on/off *)
END_STRUCT
END_TYPE
