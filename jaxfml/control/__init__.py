"""Control stage: controllers that see only the (C_D, C_L, u) history."""
