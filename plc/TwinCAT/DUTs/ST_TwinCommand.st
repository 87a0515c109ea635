(* Generated from shared/ads_contract.py by `python -m shared.plc_source`: do not edit. *)
(* ST_TwinCommand: one interpolation cycle sent by the twin; 184 bytes *)
TYPE ST_TwinCommand :
STRUCT
    nCycle        : ULINT; (* +0: cycle index within the run, 0, 1, 2, ... *)
    fAxisCmd      : ARRAY [0..4] OF LREAL; (* +8: interpolated axis command X, Y, Z (m), A, C (rad) *)
    fAxisPrecomp  : ARRAY [0..4] OF LREAL; (* +48: pre-compensated axis command u_r (m, rad) *)
    fTipRef       : ARRAY [0..2] OF LREAL; (* +88: reference tool tip (m) *)
    fOriRef       : ARRAY [0..2] OF LREAL; (* +112: reference tool orientation, unit vector tip -> pivot *)
    fTorqueOffset : ARRAY [0..4] OF LREAL; (* +136: torque/force feed-forward per drive, motor side (N m; N for linear motors) *)
    nFlags        : UDINT; (* +176: CommandFlag bits *)
    nReserved     : UDINT; (* +180 *)
END_STRUCT
END_TYPE
