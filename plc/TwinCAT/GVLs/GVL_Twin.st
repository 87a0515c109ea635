(* Generated from shared/ads_contract.py by `python -m shared.plc_source`: do not edit. *)
(* Global variable list, object name GVL_Twin: the symbols are GVL_Twin.<name> *)
{attribute 'qualified_only'}
VAR_GLOBAL
    stStatus          : ST_TwinStatus; (* 248 B, controller writes: status, poll every 100 ms *)
    stControl         : ST_TwinControl; (* 8 B, client writes *)
    stParams          : ST_TwinParams; (* 64 B, client writes *)
    nHeartbeat        : UDINT; (* 4 B, client writes: the client changes it at least every fWatchdog_s / 2 while a run is active *)
    nCmdWriteIndex    : ULINT; (* 8 B, client writes: records written so far (monotonic); write records first, then this *)
    nCmdReadIndex     : ULINT; (* 8 B, controller writes: records consumed so far (monotonic); ring slot = index mod capacity *)
    nSampleWriteIndex : ULINT; (* 8 B, controller writes: samples published so far (monotonic) *)
    nSampleReadIndex  : ULINT; (* 8 B, client writes: samples the client has read; overwriting unread ones counts in nSamplesLost *)
    aCommands         : ARRAY [0..4095] OF ST_TwinCommand; (* 753664 B, client writes: command ring: record i goes to slot i mod capacity *)
    aSamples          : ARRAY [0..4095] OF ST_TwinSample; (* 950272 B, controller writes: sample ring: sample i is in slot i mod capacity *)
END_VAR
