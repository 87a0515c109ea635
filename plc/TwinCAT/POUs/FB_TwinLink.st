(* FB_TwinLink: the controller side of the contour-twin ADS contract (docs/ads-interface.md)
   for a TwinCAT 3 PLC. Call it once per cycle of a task whose cycle time is the twin's
   interpolation cycle (2 ms). It implements the control word, the state machine, the command
   ring, the heartbeat watchdog, the sample ring and the status; it does NOT implement the
   online contour-error estimator and its Eq. 26 feedback: START with bFeedback = TRUE is
   refused (LoopError_INVALID_PARAMS), run the twin's jobs with feedback off.

   Wiring (see MAIN and docs/twincat.md): fSetpoint / fSetpointVel / fTorqueOffset go to the
   axes' external setpoint generation (MC_ExtSetPointGenFeed, or the drives' CSP objects);
   fAxisAct / fAxisVel / fMotorCurrent come back from the axes, in SI units (m, rad, A).

   Not executed here: this source is parsed by blark in the test suite and checked against
   shared/ads_contract.py, but it has not been compiled or run on a TwinCAT runtime. *)
FUNCTION_BLOCK FB_TwinLink
VAR_INPUT
    fCycleTime_s       : LREAL := 0.002;                  (* task cycle time (s) *)
    fDefaultWatchdog_s : LREAL := 1.0;                    (* used when stParams.fWatchdog_s = 0 *)
    fStopDecel         : ARRAY [0..4] OF LREAL := [3(2.0), 2(10.0)]; (* controlled stop (m/s2, rad/s2) *)
    fAxisAct           : ARRAY [0..4] OF LREAL;           (* measured positions X Y Z (m) A C (rad) *)
    fAxisVel           : ARRAY [0..4] OF LREAL;           (* measured velocities (m/s, rad/s) *)
    fMotorCurrent      : ARRAY [0..4] OF LREAL;           (* motor currents (A) *)
    bDriveFault        : BOOL;                            (* a drive disabled itself (e.g. following error) *)
    sDriveFault        : STRING(80);                      (* its text, e.g. 'X following error 49 mm' *)
END_VAR
VAR_OUTPUT
    fSetpoint     : ARRAY [0..4] OF LREAL;                (* position command this cycle (m, rad) *)
    fSetpointVel  : ARRAY [0..4] OF LREAL;                (* its difference quotient (m/s, rad/s) *)
    fTorqueOffset : ARRAY [0..4] OF LREAL;                (* torque/force feed-forward (N m, N) *)
    bRunActive    : BOOL;                                 (* setpoints come from a run or its stop *)
END_VAR
VAR
    nSequenceSeen  : UDINT;
    nCommand       : UDINT;
    nHeartbeatSeen : UDINT;
    fHeartbeatAge_s : LREAL;
    fWatchdog_s    : LREAL;
    nExpectedCycle : ULINT;
    nFill          : ULINT;
    nSlot          : ULINT;
    nSampleSlot    : ULINT;
    stRecord       : ST_TwinCommand;
    fPrevSetpoint  : ARRAY [0..4] OF LREAL;
    fStopVel       : ARRAY [0..4] OF LREAL;
    bStopping      : BOOL;
    bStopMoving    : BOOL;
    bDropAfterStop : BOOL;
    bSampling      : BOOL;
    bRecordOk      : BOOL;
    nCycleFlags    : UDINT;
    nHoldFlags     : UDINT;
    nError         : UDINT;
    sError         : STRING(80);
    fNorm2         : LREAL;
    fStep          : LREAL;
    i              : INT;
END_VAR

nCycleFlags := 0;
nError := GVL_TwinConst.LoopError_NONE;
sError := '';
FOR i := 0 TO 4 DO
    fPrevSetpoint[i] := fSetpoint[i];
END_FOR

(* 1. The control word: act once per change of nSequence, then acknowledge it. *)
IF GVL_Twin.stControl.nSequence <> nSequenceSeen THEN
    nSequenceSeen := GVL_Twin.stControl.nSequence;
    nCommand := GVL_Twin.stControl.nCommand;
    IF nCommand = GVL_TwinConst.ControlCommand_START THEN
        nFill := GVL_Twin.nCmdWriteIndex - GVL_Twin.nCmdReadIndex;
        IF GVL_Twin.stStatus.eState <> GVL_TwinConst.TwinState_IDLE
                AND GVL_Twin.stStatus.eState <> GVL_TwinConst.TwinState_DONE THEN
            nError := GVL_TwinConst.LoopError_COMMAND_REFUSED;
            sError := 'START refused (RESET first)';
        ELSIF bStopping THEN
            nError := GVL_TwinConst.LoopError_COMMAND_REFUSED;
            sError := 'START refused: axes still stopping';
        ELSIF GVL_Twin.nCmdWriteIndex <= GVL_Twin.nCmdReadIndex THEN
            nError := GVL_TwinConst.LoopError_COMMAND_REFUSED;
            sError := 'START refused: command ring empty';
        ELSIF nFill > 4096 THEN
            nError := GVL_TwinConst.LoopError_RING_OVERFLOW;
            sError := 'START refused: ring fill beyond capacity';
        ELSIF GVL_Twin.stParams.bFeedback THEN
            nError := GVL_TwinConst.LoopError_INVALID_PARAMS;
            sError := 'bFeedback: online feedback is not implemented on this PLC';
        ELSIF NOT F_TwinFinite(GVL_Twin.stParams.fWatchdog_s)
                OR GVL_Twin.stParams.fWatchdog_s < 0.0 THEN
            nError := GVL_TwinConst.LoopError_INVALID_PARAMS;
            sError := 'fWatchdog_s: need >= 0';
        ELSE
            IF GVL_Twin.stParams.fWatchdog_s > 0.0 THEN
                fWatchdog_s := GVL_Twin.stParams.fWatchdog_s;
            ELSE
                fWatchdog_s := fDefaultWatchdog_s;
            END_IF
            GVL_Twin.stStatus.eState := GVL_TwinConst.TwinState_RUNNING;
            GVL_Twin.stStatus.nJobCycle := 0;
            GVL_Twin.stStatus.nCmdLimitCycles := 0;
            nExpectedCycle := 0;
            bSampling := TRUE;
            bDropAfterStop := FALSE;
            fHeartbeatAge_s := 0.0;
            nHeartbeatSeen := GVL_Twin.nHeartbeat;
            GVL_Twin.stStatus.nLastError := GVL_TwinConst.LoopError_NONE;
            GVL_Twin.stStatus.sLastError := '';
        END_IF
    ELSIF nCommand = GVL_TwinConst.ControlCommand_HOLD THEN
        IF GVL_Twin.stStatus.eState = GVL_TwinConst.TwinState_RUNNING THEN
            bStopping := TRUE;
            nHoldFlags := GVL_TwinConst.StatusFlag_HOLD_GENERATED;
            GVL_Twin.stStatus.eState := GVL_TwinConst.TwinState_HOLDING;
        END_IF
    ELSIF nCommand = GVL_TwinConst.ControlCommand_STOP THEN
        IF GVL_Twin.stStatus.eState = GVL_TwinConst.TwinState_RUNNING THEN
            bStopping := TRUE;
            bDropAfterStop := TRUE;
            nHoldFlags := GVL_TwinConst.StatusFlag_HOLD_GENERATED;
            GVL_Twin.stStatus.eState := GVL_TwinConst.TwinState_HOLDING;
        ELSIF bStopping THEN
            bDropAfterStop := TRUE;
        ELSE
            GVL_Twin.nCmdReadIndex := GVL_Twin.nCmdWriteIndex;  (* the ring is emptied *)
            bSampling := FALSE;
            IF GVL_Twin.stStatus.eState <> GVL_TwinConst.TwinState_FAULT THEN
                GVL_Twin.stStatus.eState := GVL_TwinConst.TwinState_IDLE;
            END_IF
        END_IF
    ELSIF nCommand = GVL_TwinConst.ControlCommand_RESET THEN
        IF GVL_Twin.stStatus.eState = GVL_TwinConst.TwinState_RUNNING THEN
            nError := GVL_TwinConst.LoopError_COMMAND_REFUSED;
            sError := 'RESET refused while RUNNING';
        ELSE
            (* Back to a clean IDLE: records of an interrupted run are dropped, so the next
               job starts on an empty ring. During a controlled stop the axes brake to rest
               first (HOLDING), then the ring is emptied and the state is IDLE. *)
            IF bStopping THEN
                bDropAfterStop := TRUE;
                GVL_Twin.stStatus.eState := GVL_TwinConst.TwinState_HOLDING;
            ELSE
                GVL_Twin.nCmdReadIndex := GVL_Twin.nCmdWriteIndex;
                GVL_Twin.stStatus.eState := GVL_TwinConst.TwinState_IDLE;
                bDropAfterStop := FALSE;
            END_IF
            GVL_Twin.stStatus.nFlags := 0;
            GVL_Twin.stStatus.fLateMax_us := 0.0;
            GVL_Twin.stStatus.fComputeMax_us := 0.0;
            GVL_Twin.stStatus.nJobCycle := 0;
            GVL_Twin.stStatus.nLastError := GVL_TwinConst.LoopError_NONE;
            GVL_Twin.stStatus.sLastError := '';
            bSampling := FALSE;
        END_IF
    ELSIF nCommand <> GVL_TwinConst.ControlCommand_NONE THEN
        nError := GVL_TwinConst.LoopError_UNKNOWN_COMMAND;
        sError := 'unknown nCommand';
    END_IF
    GVL_Twin.stStatus.nCommandAck := nSequenceSeen;
END_IF

(* 2. Heartbeat watchdog. *)
IF GVL_Twin.nHeartbeat <> nHeartbeatSeen THEN
    nHeartbeatSeen := GVL_Twin.nHeartbeat;
    fHeartbeatAge_s := 0.0;
ELSE
    fHeartbeatAge_s := fHeartbeatAge_s + fCycleTime_s;
END_IF

(* 3. One record per cycle while RUNNING. *)
bRecordOk := FALSE;
IF GVL_Twin.stStatus.eState = GVL_TwinConst.TwinState_RUNNING AND NOT bStopping THEN
    IF fHeartbeatAge_s > fWatchdog_s THEN
        bStopping := TRUE;
        nHoldFlags := GVL_TwinConst.StatusFlag_HOLD_GENERATED OR GVL_TwinConst.StatusFlag_WATCHDOG;
        GVL_Twin.stStatus.eState := GVL_TwinConst.TwinState_HOLDING;
    ELSIF GVL_Twin.nCmdWriteIndex < GVL_Twin.nCmdReadIndex
            OR GVL_Twin.nCmdWriteIndex - GVL_Twin.nCmdReadIndex > 4096 THEN
        nError := GVL_TwinConst.LoopError_RING_OVERFLOW;
        sError := 'nCmdWriteIndex vs nCmdReadIndex: ring overflow';
    ELSIF GVL_Twin.nCmdWriteIndex = GVL_Twin.nCmdReadIndex THEN
        GVL_Twin.stStatus.nUnderruns := GVL_Twin.stStatus.nUnderruns + 1;
        bStopping := TRUE;
        nHoldFlags := GVL_TwinConst.StatusFlag_HOLD_GENERATED OR GVL_TwinConst.StatusFlag_UNDERRUN;
        GVL_Twin.stStatus.eState := GVL_TwinConst.TwinState_HOLDING;
    ELSE
        nSlot := GVL_Twin.nCmdReadIndex MOD 4096;
        stRecord := GVL_Twin.aCommands[nSlot];
        fNorm2 := stRecord.fOriRef[0] * stRecord.fOriRef[0] + stRecord.fOriRef[1] * stRecord.fOriRef[1]
            + stRecord.fOriRef[2] * stRecord.fOriRef[2];
        bRecordOk := F_TwinFinite(fNorm2);
        FOR i := 0 TO 4 DO
            bRecordOk := bRecordOk AND F_TwinFinite(stRecord.fAxisCmd[i])
                AND F_TwinFinite(stRecord.fAxisPrecomp[i]) AND F_TwinFinite(stRecord.fTorqueOffset[i]);
        END_FOR
        FOR i := 0 TO 2 DO
            bRecordOk := bRecordOk AND F_TwinFinite(stRecord.fTipRef[i]);
        END_FOR
        IF NOT bRecordOk THEN
            nError := GVL_TwinConst.LoopError_NON_FINITE_RECORD;
            sError := 'command record not finite';
        ELSIF stRecord.nCycle <> nExpectedCycle THEN
            bRecordOk := FALSE;
            nError := GVL_TwinConst.LoopError_CYCLE_SEQUENCE;
            sError := 'record nCycle out of sequence';
        ELSIF ABS(fNorm2 - 1.0) > 1.0E-6 THEN
            bRecordOk := FALSE;
            nError := GVL_TwinConst.LoopError_ORIENTATION_NOT_UNIT;
            sError := 'record fOriRef not a unit vector';
        ELSE
            FOR i := 0 TO 4 DO
                fSetpoint[i] := stRecord.fAxisPrecomp[i];
                fTorqueOffset[i] := stRecord.fTorqueOffset[i];
            END_FOR
            GVL_Twin.nCmdReadIndex := GVL_Twin.nCmdReadIndex + 1;
            GVL_Twin.stStatus.nJobCycle := GVL_Twin.stStatus.nJobCycle + 1;
            nExpectedCycle := nExpectedCycle + 1;
            IF (stRecord.nFlags AND GVL_TwinConst.CommandFlag_LAST) <> 0 THEN
                GVL_Twin.stStatus.eState := GVL_TwinConst.TwinState_DONE;
            END_IF
        END_IF
    END_IF
END_IF

(* 4. No record this cycle: the controlled stop (a velocity ramp per axis), or hold still. *)
IF NOT bRecordOk THEN
    FOR i := 0 TO 4 DO
        fTorqueOffset[i] := 0.0;
    END_FOR
    IF bStopping THEN
        nCycleFlags := nHoldFlags;
        bStopMoving := FALSE;
        FOR i := 0 TO 4 DO
            fStep := fStopDecel[i] * fCycleTime_s;
            IF fStopVel[i] > fStep THEN
                fStopVel[i] := fStopVel[i] - fStep;
            ELSIF fStopVel[i] < -fStep THEN
                fStopVel[i] := fStopVel[i] + fStep;
            ELSE
                fStopVel[i] := 0.0;
            END_IF
            fSetpoint[i] := fSetpoint[i] + fStopVel[i] * fCycleTime_s;
            bStopMoving := bStopMoving OR fStopVel[i] <> 0.0;
        END_FOR
        IF NOT bStopMoving THEN
            bStopping := FALSE;
            IF bDropAfterStop THEN
                bDropAfterStop := FALSE;
                GVL_Twin.nCmdReadIndex := GVL_Twin.nCmdWriteIndex;
                IF GVL_Twin.stStatus.eState = GVL_TwinConst.TwinState_HOLDING THEN
                    GVL_Twin.stStatus.eState := GVL_TwinConst.TwinState_IDLE;
                END_IF
            END_IF
        END_IF
    END_IF
END_IF
FOR i := 0 TO 4 DO
    fSetpointVel[i] := (fSetpoint[i] - fPrevSetpoint[i]) / fCycleTime_s;
    IF NOT bStopping THEN
        fStopVel[i] := fSetpointVel[i];  (* the velocity a stop starts from *)
    END_IF
END_FOR

(* 5. Drive faults and record errors end the run in FAULT; the other axes stop. *)
IF bDriveFault AND GVL_Twin.stStatus.eState <> GVL_TwinConst.TwinState_FAULT THEN
    nError := GVL_TwinConst.LoopError_FOLLOWING_ERROR;
    sError := sDriveFault;
END_IF
IF nError <> GVL_TwinConst.LoopError_NONE THEN
    GVL_Twin.stStatus.nLastError := nError;
    GVL_Twin.stStatus.sLastError := sError;
    IF nError <> GVL_TwinConst.LoopError_COMMAND_REFUSED
            AND nError <> GVL_TwinConst.LoopError_UNKNOWN_COMMAND
            AND nError <> GVL_TwinConst.LoopError_INVALID_PARAMS THEN
        GVL_Twin.stStatus.eState := GVL_TwinConst.TwinState_FAULT;
        bStopping := TRUE;
        nHoldFlags := GVL_TwinConst.StatusFlag_HOLD_GENERATED;
    END_IF
END_IF

(* 6. One sample per cycle of a run, including the cycles of its controlled stop. *)
bRunActive := bSampling;
IF bSampling THEN
    IF GVL_Twin.nSampleWriteIndex - GVL_Twin.nSampleReadIndex >= 4096 THEN
        GVL_Twin.stStatus.nSamplesLost := GVL_Twin.stStatus.nSamplesLost + 1;
    END_IF
    nSampleSlot := GVL_Twin.nSampleWriteIndex MOD 4096;
    GVL_Twin.aSamples[nSampleSlot].nCycle := GVL_Twin.stStatus.nJobCycle;
    FOR i := 0 TO 4 DO
        GVL_Twin.aSamples[nSampleSlot].fAxisAct[i] := fAxisAct[i];
        GVL_Twin.aSamples[nSampleSlot].fAxisVel[i] := fAxisVel[i];
        GVL_Twin.aSamples[nSampleSlot].fMotorCurrent[i] := fMotorCurrent[i];
        GVL_Twin.aSamples[nSampleSlot].fAxisApplied[i] := fSetpoint[i];
        GVL_Twin.aSamples[nSampleSlot].fFeedback[i] := 0.0;
    END_FOR
    GVL_Twin.aSamples[nSampleSlot].fTtpError := 0.0;   (* no online estimator on this PLC *)
    GVL_Twin.aSamples[nSampleSlot].fToriError := 0.0;
    GVL_Twin.aSamples[nSampleSlot].nIterations := 0;
    GVL_Twin.aSamples[nSampleSlot].nFlags := nCycleFlags;
    GVL_Twin.nSampleWriteIndex := GVL_Twin.nSampleWriteIndex + 1;  (* after the sample *)
    IF NOT bStopping AND GVL_Twin.stStatus.eState <> GVL_TwinConst.TwinState_RUNNING THEN
        bSampling := FALSE;
    END_IF
END_IF

(* 7. Status, every cycle. *)
GVL_Twin.stStatus.nCycle := GVL_Twin.stStatus.nCycle + 1;
GVL_Twin.stStatus.nFlags := GVL_Twin.stStatus.nFlags OR nCycleFlags;
GVL_Twin.stStatus.nCmdFill := ULINT_TO_UDINT(GVL_Twin.nCmdWriteIndex - GVL_Twin.nCmdReadIndex);
FOR i := 0 TO 4 DO
    GVL_Twin.stStatus.fAxisAct[i] := fAxisAct[i];
END_FOR
END_FUNCTION_BLOCK
