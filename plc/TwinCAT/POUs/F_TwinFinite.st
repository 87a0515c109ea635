(* F_TwinFinite: TRUE when x is neither NaN nor +/- infinity.
   IEEE 754: NaN is the only value unequal to itself; no finite LREAL exceeds 1.0E308. *)
FUNCTION F_TwinFinite : BOOL
VAR_INPUT
    x : LREAL;
END_VAR
F_TwinFinite := (x = x) AND (ABS(x) <= 1.0E308);
END_FUNCTION
