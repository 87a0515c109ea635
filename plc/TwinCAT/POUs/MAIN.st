(* MAIN: an example of wiring FB_TwinLink to five NC axes through their external setpoint
   generators (Tc2_MC2: MC_ExtSetPointGenEnable once before a run with
   Options.UseTorqueOffset := TRUE, then MC_ExtSetPointGenFeedWithTorque every cycle).
   Assumptions to adapt: the NC axes are scaled in mm and degrees (the contract is in m and
   rad), fTorqueScale converts N m (N) into the unit the drive expects for its torque offset
   (often per mille of the rated torque), and the task that calls MAIN runs at 2 ms.
   Not executed here: parsed by blark in the test suite only. *)
PROGRAM MAIN
VAR
    fbTwin       : FB_TwinLink;
    aAxis        : ARRAY [0..4] OF AXIS_REF;                  (* X, Y, Z, A, C *)
    fScale       : ARRAY [0..4] OF LREAL := [3(1000.0), 2(57.29577951308232)]; (* m -> mm, rad -> deg *)
    fTorqueScale : ARRAY [0..4] OF LREAL := [5(1.0)];         (* N m (N) -> drive torque unit *)
    nDirection   : DINT;
    bAnyFault    : BOOL;
    i            : INT;
END_VAR

bAnyFault := FALSE;
FOR i := 0 TO 4 DO
    aAxis[i].ReadStatus();
    fbTwin.fAxisAct[i] := aAxis[i].NcToPlc.ActPos / fScale[i];
    fbTwin.fAxisVel[i] := aAxis[i].NcToPlc.ActVelo / fScale[i];
    fbTwin.fMotorCurrent[i] := 0.0;   (* map the drive's actual current here if it is wanted *)
    bAnyFault := bAnyFault OR aAxis[i].Status.Error;
END_FOR
fbTwin.bDriveFault := bAnyFault;
fbTwin.sDriveFault := 'NC axis error (see the NC axis diagnostics)';
fbTwin(fCycleTime_s := 0.002);

IF fbTwin.bRunActive THEN
    FOR i := 0 TO 4 DO
        IF fbTwin.fSetpointVel[i] > 0.0 THEN
            nDirection := 1;
        ELSIF fbTwin.fSetpointVel[i] < 0.0 THEN
            nDirection := -1;
        ELSE
            nDirection := 0;
        END_IF
        MC_ExtSetPointGenFeedWithTorque(
            Position := fbTwin.fSetpoint[i] * fScale[i],
            Velocity := fbTwin.fSetpointVel[i] * fScale[i],
            Acceleration := 0.0,
            TorqueOffset := fbTwin.fTorqueOffset[i] * fTorqueScale[i],
            Direction := nDirection,
            Axis := aAxis[i]);
    END_FOR
END_IF
END_PROGRAM
