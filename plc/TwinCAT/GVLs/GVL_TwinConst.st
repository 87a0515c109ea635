(* Generated from shared/ads_contract.py by `python -m shared.plc_source`: do not edit. *)
(* GVL_TwinConst: the contract's enumeration values (UDINT on the wire) *)
{attribute 'qualified_only'}
VAR_GLOBAL CONSTANT
    TwinState_IDLE : UDINT := 0;
    TwinState_RUNNING : UDINT := 1;
    TwinState_HOLDING : UDINT := 2;
    TwinState_DONE : UDINT := 3;
    TwinState_FAULT : UDINT := 4;
    ControlCommand_NONE : UDINT := 0;
    ControlCommand_START : UDINT := 1;
    ControlCommand_HOLD : UDINT := 2;
    ControlCommand_STOP : UDINT := 3;
    ControlCommand_RESET : UDINT := 4;
    CommandFlag_LAST : UDINT := 1;
    StatusFlag_UNDERRUN : UDINT := 1;
    StatusFlag_WATCHDOG : UDINT := 2;
    StatusFlag_FEEDBACK_LIMITED : UDINT := 4;
    StatusFlag_HOLD_GENERATED : UDINT := 8;
    StatusFlag_COMMAND_LIMIT : UDINT := 16;
    LoopError_NONE : UDINT := 0;
    LoopError_NON_FINITE_RECORD : UDINT := 1;
    LoopError_CYCLE_SEQUENCE : UDINT := 2;
    LoopError_ORIENTATION_NOT_UNIT : UDINT := 3;
    LoopError_RING_OVERFLOW : UDINT := 4;
    LoopError_INVALID_PARAMS : UDINT := 5;
    LoopError_COMMAND_REFUSED : UDINT := 6;
    LoopError_UNKNOWN_COMMAND : UDINT := 7;
    LoopError_FOLLOWING_ERROR : UDINT := 8;
    LoopError_INTERNAL : UDINT := 99;
END_VAR
