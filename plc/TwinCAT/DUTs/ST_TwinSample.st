(* Generated from shared/ads_contract.py by `python -m shared.plc_source`: do not edit. *)
(* ST_TwinSample: one cycle sampled by the controller; 232 bytes *)
TYPE ST_TwinSample :
STRUCT
    nCycle        : ULINT; (* +0: cycle index within the run *)
    fAxisAct      : ARRAY [0..4] OF LREAL; (* +8: measured axis position at the start of the cycle *)
    fAxisVel      : ARRAY [0..4] OF LREAL; (* +48: axis velocity (m/s, rad/s) *)
    fMotorCurrent : ARRAY [0..4] OF LREAL; (* +88: motor current (A) *)
    fAxisApplied  : ARRAY [0..4] OF LREAL; (* +128: command applied to the drives (u_r + correction) *)
    fFeedback     : ARRAY [0..4] OF LREAL; (* +168: online contour-error correction (m, rad) *)
    fTtpError     : LREAL; (* +208: estimated tool-tip contour error (m) *)
    fToriError    : LREAL; (* +216: estimated tool-orientation contour error (rad) *)
    nIterations   : UDINT; (* +224: foot-point search iterations *)
    nFlags        : UDINT; (* +228: StatusFlag bits of this cycle *)
END_STRUCT
END_TYPE
