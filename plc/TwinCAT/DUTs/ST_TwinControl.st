(* Generated from shared/ads_contract.py by `python -m shared.plc_source`: do not edit. *)
(* ST_TwinControl: control word written by the twin; 8 bytes *)
TYPE ST_TwinControl :
STRUCT
    nCommand  : UDINT; (* +0: ControlCommand *)
    nSequence : UDINT; (* +4: increment to issue nCommand; echoed in nCommandAck *)
END_STRUCT
END_TYPE
